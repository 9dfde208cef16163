# The best policy's recipe (8750 iterations): a long explore with a larger PPO step (desired_kl 0.03),
# a settling with table V's 0.01 at twice the environments, and a fine-tune at a fixed small learning
# rate with half the action std (less exploration noise around the line the evaluation flies).
#   platform train --config experiments/recipes/powerloop-long.yaml --device cuda
base: ../racing.yaml
name: powerloop-long
env:
  curriculum:
    # table III's stages over the explore's first 1500 iterations (ρ × 1500/8750), as the policy was
    # trained: the last stage from iteration 750 on
    stages:
      - {until: 0.008571, unlocked: 1, p0: 1.0}
      - {until: 0.020571, unlocked: 2, p0: 0.55}
      - {until: 0.042857, unlocked: 4, p0: 0.45}
      - {until: 0.085714, unlocked: 6, p0: 0.4}
      - {until: 1.0, unlocked: 7, p0: 0.35}
    midloop: {start: 0.017143, full_at: 0.042857, theta_switch: 0.042857}
train:
  save_interval: 250
  stages:
    - name: explore
      iterations: 8500
      overrides: {ppo.desired_kl: 0.03}
    - name: settle
      iterations: 150
      overrides: {ppo.desired_kl: 0.01, env.num_envs: 8192}
    - name: finetune
      iterations: 100
      learning_rate: 5.0e-5
      action_std_scale: 0.5
      overrides: {ppo.schedule: fixed}
