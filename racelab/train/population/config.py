"""A population file: the members of one population training, as one experiment and per-member changes.

```yaml
name: lr-sweep            # the population (the group's training folder: runs/<name> by default)
base: ../racing.yaml      # every member starts from this experiment (a path relative to this file)
set:                      # optional: dotted keys set on every member
  env.num_envs: 256
  train.iterations: 150
members:                  # one entry per member: its name and its own dotted keys
  - name: baseline
  - name: lr-1e-3
    set: {ppo.learning_rate: 1.0e-3}
  - name: speed-bonus
    set: {env.reward.scales.speed: 0.5, train.seed: 1}
```

A member's configuration is `base` with the file's `set`, then the member's `set`, then the command's
options; the keys that must be equal for all members (`racelab.train.population.members.SHARED_KEYS`)
are checked after that.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from racelab.config import ConfigError, RaceConfig, load_config, resolve
from racelab.train.population.members import check_members

_TOP_KEYS = {"name", "base", "set", "members"}
_MEMBER_KEYS = {"name", "set"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ConfigError(f"{where}: expected a mapping of dotted keys to values (got {value!r})")
    return value


def load_population(path: str | Path, overrides: dict[str, Any] | None = None) -> tuple[str, list[RaceConfig]]:
    """The population of the file `path`: (its name, the members' configurations). `overrides`: dotted
    keys set on every member last (the command's options). Errors name the file, the member and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"population file {path} does not exist")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping with name, base, set and members")
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(_TOP_KEYS))})")
    name = raw.get("name", path.stem)
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(f"{path}: name: letters, digits, '.', '-' and '_' (got {name!r})")
    base = raw.get("base")
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: the path of the members' experiment YAML (got {base!r})")
    base_path = (path.parent / base).resolve()
    shared = _mapping(raw.get("set"), f"{path}: set")
    members = raw.get("members")
    if not isinstance(members, list) or not members:
        raise ConfigError(f"{path}: members: a list of at least one member (got {members!r})")
    configs = []
    for k, entry in enumerate(members):
        where = f"{path}: members.{k}"
        entry = {} if entry is None else entry
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: expected a mapping with name and set (got {entry!r})")
        bad = sorted(set(entry) - _MEMBER_KEYS)
        if bad:
            raise ConfigError(f"{where}: unknown key {bad[0]!r} (allowed: name, set)")
        member_name = entry.get("name", f"{name}-{k}")
        if not isinstance(member_name, str) or not _NAME.match(member_name):
            raise ConfigError(f"{where}: name: letters, digits, '.', '-' and '_' (got {member_name!r})")
        own = _mapping(entry.get("set"), f"{where}.set")
        try:
            cfg = load_config(base_path, {**shared, **own})
            cfg = resolve({**(overrides or {}), "name": member_name}, cfg)
        except ConfigError as exc:
            raise ConfigError(f"{where} ({member_name}): {exc}") from None
        configs.append(cfg)
    try:
        check_members(configs)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return name, configs
