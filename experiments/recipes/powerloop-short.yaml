# About the seed's budget (1650 iterations): explore with a larger PPO step (desired_kl 0.03), then settle
# with table V's 0.01 at twice the environments.
#   platform train --config experiments/recipes/powerloop-short.yaml --device cuda
base: ../racing.yaml
name: powerloop-short
train:
  save_interval: 250
  stages:
    - name: explore
      iterations: 1500
      overrides: {ppo.desired_kl: 0.03}
    - name: settle
      iterations: 150
      overrides: {ppo.desired_kl: 0.01, env.num_envs: 8192}
