"""Batched quadrotor physics in Warp kernels: vehicle parameters, tracks, gates, collisions."""

from racelab.sim.params import EnvParams, VehicleParams
from racelab.sim.quadsim import QuadSim
from racelab.sim.track import Track, TrackError, available_tracks, load_track

__all__ = ["EnvParams", "QuadSim", "Track", "TrackError", "VehicleParams", "available_tracks", "load_track"]
