# Lane keeping, CPU-sized: trains in minutes on 2 cores and shows learning.
# Kinematic robot, a 60x80 internal camera (same 120-degree field of view), and a small policy:
# the frame average-pooled to 30x40, then a 64-32 tanh MLP. XLA:CPU runs convolutions inside
# loops slowly, so the epoch/minibatch loops are unrolled. No domain randomisation.
# The full GPU config (seed network, MJX physics, randomisation) is configs/lane_keeping.yaml.
task: lane_keeping
env:
  backend: kinematic
  camera: {width: 80, height: 60}
  texel_mm: 10.0
network:
  conv_features: []
  conv_kernels: []
  conv_strides: []
  hidden: [64, 32]
  pool: 2
  # The steering mean is odd under a left-right flip of the frame (network.mirror), so views that
  # look the same mirrored (the bare road inside the unmarked crossing) steer straight by
  # construction; without it the steering these views got drifted during training and most runs
  # ended off the road there (benchmarks/results/lane_quick_preset_stability_cpu.json).
  mirror: [-1]
ppo:
  num_envs: 64
  unroll_length: 32
  num_minibatches: 4
  total_env_steps: 1_200_000
  updates_per_chunk: 1
  unroll_update: true
  normalize_rewards: true
  anneal_learning_rate: true
loop:
  eval_every_chunks: 100
  checkpoint_every_chunks: 25
eval:
  seeds: 1
  randomization: false
  max_steps: 1500
  video_steps: 0  # the rollout GIF: the whole episode
export:
  on_finish: true
