"""The tracks the racing task flies, for the layers above the task (the search, the API, the reports, the
command line): which names exist, loading one, and checking a configuration's track before anything is
queued. The files and their geometry are racelab.sim.track's.
"""

from __future__ import annotations

from racelab.config import RaceConfig
from racelab.sim.track import Track, TrackError, available_tracks, load_track

__all__ = ["Track", "TrackError", "available_tracks", "check_track", "load_track"]


def check_track(cfg: RaceConfig) -> None:
    """Load the track of a configuration (`cfg.env.track`) before anything is queued or written: a bad track
    is one TrackError naming the key and the file.
    """
    try:
        load_track(cfg.env.track)
    except TrackError as exc:
        raise TrackError(f"env.track: {exc}") from None
