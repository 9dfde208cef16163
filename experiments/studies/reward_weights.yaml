# Search over the scales of the seed's active reward terms (table I) and the progress distance scale σ_d (eq. 2).
name: reward_weights
description: Scales of the seed's reward terms gate, progress, time and death, and σ_d (eqs. 1–4).
base: experiments/racing.yaml
space:
  env.reward.scales.gate: {low: 10.0, high: 120.0, log: true}
  env.reward.scales.progress: {low: 2.0, high: 40.0, log: true}
  env.reward.scales.time: {low: -0.3, high: -0.005}
  env.reward.scales.death: {low: -200.0, high: -10.0}
  env.reward.sigma_d: {low: 1.0, high: 8.0, log: true}
sampler: tpe
pruner: median
trials: 24
seeds_per_trial: 2
evaluation: {protocol: flying, num_envs: 16}
presets:
  # A laptop budget: 2 CPU cores, 4 trials in under 10 minutes. Short training on take-off starts only
  # (the first curriculum stage: lift off and pass gate 0), no mid-loop resets, 16 race starts per evaluation.
  quick:
    trials: 4
    seeds_per_trial: 1
    evaluation: {protocol: flying, num_envs: 16}
    overrides:
      env.num_envs: 384
      train.iterations: 150
      train.save_interval: 50
      train.device: cpu
      env.curriculum.stages:
        - {until: 1.0, unlocked: 1, p0: 1.0}
      env.curriculum.midloop.enabled: false
  # A short GPU budget (the GPU ablation report): the seed's configuration and curriculum compressed into
  # 250 iterations of 4096 envs (1/6 of the seed's 147M env steps), robustness evaluation over 1000 envs.
  gpu_short:
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.iterations: 250
      train.save_interval: 50
      train.device: cuda
  # The seed's budget on a GPU: 4096 envs, 1500 iterations, robustness evaluation.
  full:
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.device: cuda
