# Which of the paper's optional reward terms help (section II: speed bonus, action smoothness, crash
# penalty, entry half-plane, projection-based progress), and their weights. An optional parameter is
# first switched on or off (off = scale 0 = the seed's final configuration).
name: reward_terms
description: The seed's ablated reward terms, each on/off and scaled.
base: experiments/racing.yaml
space:
  env.reward.scales.speed: {low: 0.05, high: 2.0, log: true, optional: true, off_value: 0.0}
  env.reward.scales.smooth: {low: -1.0, high: -0.001, optional: true, off_value: 0.0}
  env.reward.scales.crash: {low: -5.0, high: -0.05, optional: true, off_value: 0.0}
  env.reward.scales.entry: {low: 1.0, high: 50.0, log: true, optional: true, off_value: 0.0}
  env.reward.progress: {choices: [global, projection]}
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
      env.curriculum.stages:
        - {until: 1.0, unlocked: 1, p0: 1.0}
      env.curriculum.midloop.enabled: false
  full:
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.device: cuda
