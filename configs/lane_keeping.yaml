# Lane keeping, full GPU config: MJX physics, the seed's network, domain randomisation on.
# One H100: 4096 envs x 32 steps per update, 5 epochs, 32 minibatches of 4096 frames.
task: lane_keeping
env:
  backend: mjx
  # MJX solver capped at 8 iterations / 8 line-search steps: the robot drives as at MuJoCo's 100/50
  # (benchmarks/results/lane_mjx_solver_caps_cpu.json) and the env runs 3.26x faster on an H100
  # (benchmarks/results/lane_env_solver_caps_gpu_h100.json)
  solver_iterations: 8
  solver_ls_iterations: 8
  spawn_jitter_mm: 30.0
  spawn_jitter_deg: 8.0
  randomization:
    brightness: 0.15
    contrast: 0.25
    gamma: 0.3
    noise_std: 0.04
    blur: 0.8
    vignetting: 0.35
    camera_height_mm: 15.0
    camera_pitch_deg: 4.0
    wheel_radius: 0.05
    motor_gain: 0.1
    motor_deadband_mm_s: 15.0
    floor_friction: [0.6, 1.2]
    max_latency_steps: 2
ppo:
  num_envs: 4096
  unroll_length: 32
  # 32 minibatches, not 8: the same compute per update in 4x the gradient steps. With 8 the config had not
  # learned to drive after 50 updates (benchmarks/results/lane_competence_courses64_gpu_h100.json); on the CPU
  # preset, 32 reach median progress 1.0 by update 20 where 4 are at 0.57
  # (benchmarks/results/lane_minibatches_courses_quick_cpu.json). Its GPU rate is not measured yet.
  num_minibatches: 32
  total_env_steps: 20_000_000
  updates_per_chunk: 5
  normalize_rewards: true
loop:
  eval_every_chunks: 6
  checkpoint_every_chunks: 6
eval:
  seeds: 3
  randomization: true
