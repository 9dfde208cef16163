# The short recipe with the best recipe's fine-tune (1750 iterations): explore with desired_kl 0.03, settle
# with 0.01 at twice the environments, then 100 iterations at a fixed small learning rate with half the
# action std. The base of the fast_policy study (experiments/studies/fast_policy.yaml).
#   platform train --config experiments/recipes/powerloop-short-finetune.yaml --device cuda
base: ../racing.yaml
name: powerloop-short-finetune
train:
  save_interval: 250
  stages:
    - name: explore
      iterations: 1500
      overrides: {ppo.desired_kl: 0.03}
    - name: settle
      iterations: 150
      overrides: {ppo.desired_kl: 0.01, env.num_envs: 8192}
    - name: finetune
      iterations: 100
      learning_rate: 5.0e-5
      action_std_scale: 0.5
      overrides: {ppo.schedule: fixed}
