# Four members of one population: the seed's configuration and three changes of it, trained together in
# one process on one environment of 4 × env.num_envs (platform train --population-config THIS_FILE).
# Each member is a run of its own (runs/reward-sweep/<k>-<name>), as if it had been trained alone.
name: reward-sweep
base: ../racing.yaml
members:
  - name: seed
  - name: speed-bonus
    set: {env.reward.scales.speed: 0.5}
  - name: lower-time-penalty
    set: {env.reward.scales.time: -0.04}
  - name: seed-1
    set: {train.seed: 1}
