"""Training (rsl_rl OnPolicyRunner), checkpoints, evaluation and lap timing."""
