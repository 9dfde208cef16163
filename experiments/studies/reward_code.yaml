# Eureka-style search over reward code (Ma et al., 2023): rounds of candidate reward programs
# rendered from templates (racelab/search/templates), each trained and evaluated as a run, with per-term
# reward reflection recorded; the best program is the parent of the next round. `--proposer CMD` swaps
# the templates for a user command (an LLM client, for instance) that reads the reflection as JSON.
name: reward_code
kind: reward_code
description: Reward programs from the term library (seed terms, velocity alignment through the gate, productive speed, attitude-thrust-next-gate coupling), mutated and recombined from the best.
base: experiments/racing.yaml
# The seed's reward (table I) as a program: round 1's first candidate, the baseline.
initial:
  terms:
    - {form: progress, weight: 15.0, params: {clip: 1.0, clip_tight_pair: true}}
    - {form: gate, weight: 55.0}
    - {form: time, weight: -0.08}
rounds: 5
samples: 16
seed: 0
recombine_p: 0.25
train_seed: 0
proposer_timeout_s: 300
evaluation: {protocol: flying, num_envs: 16}
presets:
  # A laptop budget: 2 CPU cores, 2 rounds × 2 candidates in under 10 minutes (about 1.5 min a candidate).
  # Short training on take-off starts only (the first curriculum stage: lift off and pass gate 0), no
  # mid-loop resets.
  quick:
    rounds: 2
    samples: 2
    evaluation: {protocol: flying, num_envs: 16}
    overrides:
      env.num_envs: 384
      train.iterations: 100
      train.save_interval: 50
      train.device: cpu
      env.curriculum.stages:
        - {until: 1.0, unlocked: 1, p0: 1.0}
      env.curriculum.midloop.enabled: false
  # A short GPU budget (as reward_weights' gpu_short): 250 iterations × 4096 envs per candidate; run with
  # --slots 6 on one GPU.
  gpu_short:
    rounds: 2
    samples: 6
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.iterations: 250
      train.save_interval: 50
      train.device: cuda
  # The seed's budget on a GPU (Eureka's 5 rounds × 16 samples), robustness evaluation.
  full:
    evaluation: {protocol: robust, num_envs: 1000}
    overrides:
      train.device: cuda
