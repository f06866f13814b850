# mjxlab's PPO on an env of your own: the shipped example (tasks/ppo/examples.py, docs/own_env.md).
# Any `package.module:function` returning a brax Env works the same way. CPU: about a minute.
task: ppo
env:
  make: mjxlab.tasks.ppo.examples:make_point_mass
  episode_length: 100
ppo:
  num_envs: 128
  unroll_length: 20
  num_minibatches: 4
  num_epochs: 4
  total_env_steps: 300_000
  updates_per_chunk: 10
  reward_scale: 1.0
loop:
  eval_every_chunks: 3
  checkpoint_every_chunks: 6
