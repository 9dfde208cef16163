name: racing
env:
  track: powerloop
  num_envs: 8192
  privileged_critic: true
  reward:
    scales:
      progress: 15.0
      gate: 55.0
      time: -0.08
      speed: 0.0
      smooth: 0.0
      crash: 0.0
      entry: 0.0
      death: -80.0
    sigma_d: 3.0
    progress: global
    clip_tight_pair_progress: true
    speed_scale: 3.0
    entry_threshold: 0.15
    code: null
  termination:
    z_max: 3.0
    z_min: 0.1
    z_min_after_s: 1.5
    crash_warmup_steps: 100
    crash_threshold: 100
    wrong_way: false
    episode_length_s: 30.0
  curriculum:
    enabled: true
    stages:
    - until: 0.05
      unlocked: 1
      p0: 1.0
    - until: 0.12
      unlocked: 2
      p0: 0.55
    - until: 0.25
      unlocked: 4
      p0: 0.45
    - until: 0.5
      unlocked: 6
      p0: 0.4
    - until: 1.0
      unlocked: 7
      p0: 0.35
    midloop:
      enabled: true
      start: 0.1
      full_at: 0.25
      fraction: 0.3
      theta_max_early: 2.0943951023931953
      theta_max: 3.141592653589793
      theta_switch: 0.25
      height_base: 0.8
      height_span: 1.5
      height_noise: 0.15
      speed: 2.0
      speed_drop: 0.7
      speed_noise: 0.3
  resets:
    distance:
    - 0.5
    - 3.0
    lateral: 1.0
    height_noise: 0.3
    attitude_noise:
    - 0.1
    - 0.1
    - 0.2
    speed:
    - 1.5
    - 4.0
    start_height: 0.05
  randomization:
    enabled: true
    thrust_to_weight:
      low: 0.95
      high: 1.05
    drag_xy:
      low: 0.5
      high: 2.0
    drag_z:
      low: 0.5
      high: 2.0
    kp_roll_pitch:
      low: 0.85
      high: 1.15
    ki_roll_pitch:
      low: 0.85
      high: 1.15
    kd_roll_pitch:
      low: 0.7
      high: 1.3
    kp_yaw:
      low: 0.85
      high: 1.15
    ki_yaw:
      low: 0.85
      high: 1.15
ppo:
  learning_rate: 0.0003
  schedule: adaptive
  desired_kl: 0.01
  clip_param: 0.2
  gamma: 0.99
  lam: 0.95
  entropy_coef: 0.0
  max_grad_norm: 1.0
  value_loss_coef: 1.0
  num_learning_epochs: 5
  num_mini_batches: 4
  num_steps_per_env: 24
  actor_hidden_dims:
  - 128
  - 128
  critic_hidden_dims:
  - 512
  - 256
  - 128
  - 128
  activation: elu
  init_noise_std: 1.0
  obs_normalization: false
  update: cuda_graph
train:
  iterations: 1650
  seed: 0
  device: cpu
  save_interval: 50
  eval_interval: 50
  eval_protocol: robust
  eval_envs: 64
  random_episode_clock: true
