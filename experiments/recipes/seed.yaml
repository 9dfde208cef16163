# The seed paper's configuration as a one-stage recipe: 1500 PPO iterations at 4096 environments with the
# reward weights of table I, the curriculum of table III, the randomisation of table IV and the PPO of
# table V (experiments/racing.yaml).
#   platform train --config experiments/recipes/seed.yaml --device cuda
base: ../racing.yaml
name: seed
train:
  stages:
    - name: train
      iterations: 1500
