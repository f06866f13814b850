# Lane keeping on a distribution of courses, CPU-sized: lane_keeping_quick.yaml's settings, but
# each env draws one of 64 generated courses (course_gen seeds 0-63) at every reset; the run
# records them in courses.json. Evaluate on held-out ones:
#   mjxlab eval RUN --generate 1000-1031        (seeds 0-63 are refused: trained on)
#   mjxlab eval RUN --tracks carolo_alt
# Training-time evaluations drive the first eval.train_courses (8) training courses.
# (lane_keeping_quick.yaml's notes:) Lane keeping, CPU-sized: trains in minutes on 2 cores and shows learning.
# Kinematic robot, a 60x80 internal camera (same 120-degree field of view), and a small policy:
# the frame average-pooled to 30x40, then a 64-32 tanh MLP. XLA:CPU runs convolutions inside
# loops slowly, so the epoch/minibatch loops are unrolled. No domain randomisation.
# The full GPU config (seed network, MJX physics, randomisation) is configs/lane_keeping.yaml.
task: lane_keeping
env:
  backend: kinematic
  camera: {width: 80, height: 60}
  texel_mm: 10.0
  tracks:
    generate: {count: 64, first_seed: 0}
network:
  conv_features: []
  conv_kernels: []
  conv_strides: []
  hidden: [64, 32]
  pool: 2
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
