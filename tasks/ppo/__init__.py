"""Bring-your-own-env PPO: any MuJoCo Playground, brax or import-path env on mjxlab's PPO."""
