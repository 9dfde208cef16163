# Faster laps than hand tuning: Optuna over the reward scales, γ and the recipe's stages (the explore's PPO
# step and length, the settle's length), each trial the three-stage recipe of
# experiments/recipes/powerloop-short-finetune.yaml at the full budget, judged by the robust protocol
# (1000 randomised vehicles: mean three-lap time + 30 s × the failed share).
#   platform search --study fast_policy --preset full
name: fast_policy
description: Reward scales, γ and the recipe's explore and settle stages of the short fine-tuned recipe.
base: experiments/recipes/powerloop-short-finetune.yaml
space:
  train.stages.0.iterations: {low: 1200, high: 2400, integer: true}
  train.stages.0.overrides.ppo.desired_kl: {low: 0.015, high: 0.045, log: true}
  train.stages.1.iterations: {low: 100, high: 300, integer: true}
  env.reward.scales.progress: {low: 8.0, high: 30.0, log: true}
  env.reward.scales.gate: {low: 25.0, high: 110.0, log: true}
  env.reward.scales.time: {low: -0.3, high: -0.02}
  ppo.gamma: {low: 0.985, high: 0.997}
sampler: tpe
pruner: median
pruner_warmup: 0.3
trials: 24
seeds_per_trial: 1
evaluation: {protocol: robust, num_envs: 1000}
presets:
  # A smoke test on 2 CPU cores: the three stages at a toy length, take-off starts only.
  quick:
    trials: 2
    evaluation: {protocol: flying, num_envs: 4}
    overrides:
      env.num_envs: 64
      train.stages.0.iterations: 10
      train.stages.1.iterations: 4
      train.stages.1.overrides.env.num_envs: 128
      train.stages.2.iterations: 4
      train.save_interval: 5
      train.device: cpu
      env.curriculum.stages:
        - {until: 1.0, unlocked: 1, p0: 1.0}
      env.curriculum.midloop.enabled: false
  full:
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.device: cuda
