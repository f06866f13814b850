# The smallest lane-keeping run that exercises every part of the loop (tests only).
task: lane_keeping
env:
  backend: kinematic
  camera: {width: 40, height: 30}
  texel_mm: 20.0
network:
  conv_features: []
  conv_kernels: []
  conv_strides: []
  hidden: [16]
  pool: 2
ppo:
  num_envs: 8
  unroll_length: 8
  num_minibatches: 2
  total_env_steps: 384
  updates_per_chunk: 2
  unroll_update: false  # XLA:CPU compiles the unrolled update (20 gradient steps per chunk here) ~6x slower
loop:
  eval_every_chunks: 3
  checkpoint_every_chunks: 2
  progress_bar: false
eval:
  seeds: 1
  randomization: false
  max_steps: 30
  video_steps: 5
export:
  on_finish: false
