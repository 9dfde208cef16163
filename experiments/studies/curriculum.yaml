# Search over the reset curriculum (table III): stage boundaries, the p0 schedule and the mid-loop share.
name: curriculum
description: Stage boundaries ρ, gate-0 probability p0 per stage and the powerloop mid-loop fraction.
base: experiments/racing.yaml
space:
  env.curriculum.stages.0.until: {low: 0.02, high: 0.10}
  env.curriculum.stages.1.until: {low: 0.10, high: 0.20}
  env.curriculum.stages.2.until: {low: 0.20, high: 0.35}
  env.curriculum.stages.3.until: {low: 0.35, high: 0.70}
  env.curriculum.stages.1.p0: {low: 0.3, high: 0.8}
  env.curriculum.stages.2.p0: {low: 0.2, high: 0.7}
  env.curriculum.stages.3.p0: {low: 0.15, high: 0.6}
  env.curriculum.stages.4.p0: {low: 0.1, high: 0.5}
  env.curriculum.midloop.fraction: {low: 0.0, high: 0.5}
sampler: tpe
pruner: median
trials: 24
seeds_per_trial: 2
evaluation: {protocol: flying, num_envs: 16}
presets:
  quick:
    trials: 4
    seeds_per_trial: 1
    evaluation: {protocol: flying, num_envs: 16}
    overrides:
      env.num_envs: 384
      train.iterations: 150
      train.save_interval: 50
      train.device: cpu
  full:
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.device: cuda
