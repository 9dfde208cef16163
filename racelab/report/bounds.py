"""The gap to physics: a three-lap time beside its ratio to the point-mass bound of the run's track.

The bound is a property of the track (`point_mass_bound_s` in its YAML file, `racelab.tasks.tracks`):
powerloop's is 12.2 s; a track without one shows no ratio. A run names its track in its resolved config
(`env.track`); a track that cannot be loaded here (a path from another machine) shows no ratio either.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path

from racelab.config import EnvConfig
from racelab.runs import Run
from racelab.tasks.tracks import TrackError, load_track

DEFAULT_TRACK = EnvConfig.model_fields["track"].default


@lru_cache(maxsize=64)
def track_bound_s(track: str) -> float | None:
    """The point-mass bound of three flying laps of `track` (a name or a YAML path) [s]; None where the track
    file gives none or cannot be loaded.
    """
    try:
        return load_track(track).point_mass_bound_s
    except TrackError:
        return None


def run_track(run: Run) -> str:
    """The track a run flew: its config's env.track (the default track where the config leaves it out)."""
    return str(((run.config or {}).get("env") or {}).get("track") or DEFAULT_TRACK)


def runs_bound(runs: Iterable[Run]) -> tuple[str | None, float | None]:
    """(track, bound [s]) shared by `runs`; (None, None) when they flew different tracks or there are none."""
    tracks = {run_track(r) for r in runs}
    if len(tracks) != 1:
        return None, None
    (track,) = tracks
    return track, track_bound_s(track)


def ratio(time_s: float | None, bound_s: float | None) -> str:
    """Time ÷ bound with two decimals ("1.25"); "—" without a time or a bound."""
    return "—" if time_s is None or bound_s is None else f"{time_s / bound_s:.2f}"


def bounds_note(tracks: dict[str, float | None]) -> str:
    """One sentence naming the bound of each track of a table, for the line under it."""
    known = [f"{t} {b:g} s" for t, b in sorted(tracks.items()) if b is not None]
    unknown = sorted(t for t, b in tracks.items() if b is None)
    parts = []
    if known:
        parts.append("÷ bound: the three-lap time over the track's point-mass bound (a minimum-time optimisation "
                     f"of a point mass with the same thrust limit through the gate openings): {', '.join(known)}")
    if unknown:
        parts.append(f"no bound known for {', '.join(unknown)} (—)")
    return "; ".join(parts) + "." if parts else ""


#: The committed policy folders whose flying laps are the hand-tuned references of a track.
POLICIES = Path(__file__).resolve().parents[2] / "experiments" / "policies"


def best_committed_policy(track: str, policies: Path = POLICIES) -> tuple[str, float] | None:
    """(folder, three flying laps [s]) of the fastest committed policy of `track` (its `eval.json` flying
    evaluation; a folder's track is its config's env.track); None where no folder flies it.
    """
    import json

    import yaml

    best = None
    for folder in sorted(policies.glob("*/")) if policies.is_dir() else []:
        try:
            flying = json.loads((folder / "eval.json").read_text())["flying"]
            config = yaml.safe_load((folder / "config.yaml").read_text()) or {}
        except (OSError, KeyError, ValueError, TypeError):
            continue
        if str((config.get("env") or {}).get("track") or DEFAULT_TRACK) != track:
            continue
        t = flying.get("three_lap_time_s")
        if t is not None and flying.get("success_rate") and (best is None or t < best[1]):
            best = (f"experiments/policies/{folder.name}", float(t))
    return best


def reference_rows(track: str, time_s: float | None, label: str, policies: Path = POLICIES) -> list[dict]:
    """A result's three flying laps against the track's references: the fastest committed (hand-tuned)
    policy, the published times of the track file, and the point-mass bound; each with its ratio to the bound
    and the result's difference to it [s].
    """
    try:
        spec = load_track(track)
    except TrackError:
        return []
    bound = spec.point_mass_bound_s
    rows = [{"label": label, "time_s": time_s, "source": "this report"}]
    if (committed := best_committed_policy(track, policies)) is not None:
        rows.append({"label": f"best committed policy ({committed[0]})", "time_s": committed[1],
                     "source": f"{committed[0]}/eval.json"})
    rows += [{"label": r.label, "time_s": r.three_laps_s, "source": r.source} for r in spec.reference_laps]
    if bound is not None:
        rows.append({"label": "point-mass bound", "time_s": bound, "source": f"experiments/tracks ({track})"})
    for row in rows:
        row["ratio"] = ratio(row["time_s"], bound)
        row["delta"] = "—" if time_s is None or row["time_s"] is None or row is rows[0] else \
            f"{time_s - row['time_s']:+.2f}".replace("-", "−")
    return rows
