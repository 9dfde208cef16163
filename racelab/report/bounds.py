"""The gap to physics: a three-lap time beside its ratio to the point-mass bound of the run's track.

The bound is a property of the track (`point_mass_bound_s` in its YAML file, `racelab.tasks.tracks`):
powerloop's is 12.2 s; a track without one shows no ratio. A run names its track in its resolved config
(`env.track`); a track that cannot be loaded here (a path from another machine) shows no ratio either.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache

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
