"""Population training: K members in one process on one environment of K·N envs, one batched PPO.

`train_population` trains them (each member a run directory as a lone run's); `check_members` says which
configuration keys must be equal; `BatchedMLPModels` and `BatchedPPO` are the batched networks and update.
"""

from racelab.train.population.batched_policy import BatchedMLPModels
from racelab.train.population.batched_ppo import BatchedPPO, MemberUpdate
from racelab.train.population.members import SHARED_KEYS, UNSUPPORTED, check_members
from racelab.train.population.trainer import train_population

__all__ = ["SHARED_KEYS", "UNSUPPORTED", "BatchedMLPModels", "BatchedPPO", "MemberUpdate", "check_members",
           "train_population"]
