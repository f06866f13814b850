# MuJoCo Playground's ReacherEasy (dm_control suite) on mjxlab's PPO, CPU-sized.
# Playground's published brax_ppo_config for it (mujoco_playground.config.dm_control_suite_params)
# with the batch scaled to a CPU: 2048 -> 256 envs, one unroll of 30 steps per update (16 on
# the GPU) in 8 minibatches (brax: batch_size 32 x 8 minibatches = 256 envs), 16 -> 4 epochs; discount 0.995,
# lr 1e-3, entropy 0.01, reward scaling 10, observation normalisation, episodes of 1000 steps.
# The network is brax's PPO default (policy 4x32, value 5x256, swish, state-dependent std).
# On a GPU, Playground's full budget and batch: ppo.num_envs=2048 ppo.unrolls_per_update=16
# ppo.num_minibatches=32 ppo.num_epochs=16 ppo.total_env_steps=60_000_000 (benchmarks/playground/vs_brax.py runs brax PPO beside it).
task: ppo
env:
  playground: ReacherEasy
  impl: auto  # jax on CPU
  episode_length: 1000
ppo:
  num_envs: 256
  unroll_length: 30
  num_minibatches: 8
  num_epochs: 4
  total_env_steps: 2_000_000
  updates_per_chunk: 10
  gamma: 0.995
  learning_rate: 1.0e-3
  entropy_coef: 0.01
  reward_scale: 10.0
  normalize_observations: true
loop:
  eval_every_chunks: 3
  checkpoint_every_chunks: 6
eval:
  episodes: 16
  periodic_episodes: 8
