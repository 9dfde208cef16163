"""Race tracks: YAML files of gates, loaded into positions, rotations, normals and corners.

A track file (see `experiments/tracks/*.yaml`) lists gates as position (x, y, z) and yaw ψ; roll and pitch
are zero. The gate rotation is R = Rz(ψ) (Euler 'xyz' with zero roll and pitch); its first column is the
gate normal n = (cos ψ, sin ψ, 0). The drone passes a gate moving along −n. Opening corners in the gate
frame are (0, ±s/2, ±s/2); the solid frame spans |y|, |z| from s/2 to s/2 + frame width and is `depth`
deep along the normal.

Corner order (used everywhere, including the observation): (0, +h, +h), (0, −h, +h), (0, −h, −h),
(0, +h, −h) with h = s/2, i.e. counter-clockwise seen from the approach side, starting top-left.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

#: Folders searched for a track given by name, in this order (besides $RACELAB_TRACKS).
_REPO_TRACKS = Path(__file__).resolve().parents[2] / "experiments" / "tracks"


class GateSpec(BaseModel):
    """One gate of a track file."""

    model_config = ConfigDict(extra="forbid")

    x: float = Field(description="Gate centre x [m], world frame.")
    y: float = Field(description="Gate centre y [m], world frame.")
    z: float = Field(gt=0, description="Gate centre height [m].")
    yaw: float = Field(ge=-2 * math.pi, le=2 * math.pi, description="Gate yaw ψ [rad]; normal (cos ψ, sin ψ, 0).")


class GateGeometry(BaseModel):
    """Geometry shared by all gates of a track."""

    model_config = ConfigDict(extra="forbid")

    opening: float = Field(1.0, gt=0, description="Side length s of the square opening [m].")
    frame_width: float = Field(0.2, gt=0, description="Width of the solid frame around the opening [m].")
    depth: float = Field(0.04, gt=0, description="Thickness of the frame along the gate normal [m].")


class ReferenceLaps(BaseModel):
    """A published three-lap time on a track, for reports to hold results against."""

    model_config = ConfigDict(extra="forbid")

    label: str = Field(min_length=1, description="Whose time, and how it was flown.")
    three_laps_s: float = Field(gt=0, description="Three flying laps [s].")
    source: str = Field("", description="Where it is reported.")


class TrackSpec(BaseModel):
    """A track file: a name, an optional description, the gate geometry and the gates in flight order."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, description="Track name (usually the file stem).")
    description: str = Field("", description="Free text.")
    gate: GateGeometry = Field(default_factory=GateGeometry, description="Gate geometry.")
    gates: list[GateSpec] = Field(min_length=2, description="Gates in the order they are flown.")
    point_mass_bound_s: float | None = Field(
        None, gt=0, description="Lower bound of three flying laps [s] for a point mass with the vehicle's "
        "thrust limit (a minimum-time optimisation through the gate openings); reports show lap times beside "
        "their ratio to it. None: not known for this track.",
    )
    reference_laps: list[ReferenceLaps] = Field(
        default_factory=list, description="Published three-lap times on this track that study reports show "
        "the best trial against.",
    )


class TrackError(ValueError):
    """A track file could not be found or is invalid."""


@dataclass(frozen=True)
class Track:
    """Gate geometry of a track as arrays (float64, numpy; the simulator copies them to its device).

    Attributes:
        name: Track name.
        positions: Gate centres. Shape: (num_gates, 3).
        yaws: Gate yaws ψ. Shape: (num_gates,).
        rotations: Gate-to-world rotations R = Rz(ψ). Shape: (num_gates, 3, 3).
        normals: Gate normals n (first column of R). Shape: (num_gates, 3).
        corners: World-frame opening corners in the module's corner order. Shape: (num_gates, 4, 3).
        geometry: Opening, frame width and depth.
        frame_ids: Indices of the gates whose solid frame is distinct; a gate flown twice (e.g. powerloop
            gate 6 = gate 3 the other way) is one physical frame. Shape: (num_frames,).
        point_mass_bound_s: The point-mass lower bound of three flying laps [s]; None where not known.
        reference_laps: Published three-lap times on the track.
    """

    name: str
    positions: np.ndarray
    yaws: np.ndarray
    rotations: np.ndarray
    normals: np.ndarray
    corners: np.ndarray
    geometry: GateGeometry
    frame_ids: np.ndarray
    point_mass_bound_s: float | None = None
    reference_laps: tuple[ReferenceLaps, ...] = ()

    @property
    def num_gates(self) -> int:
        """Number of gates in flight order."""
        return len(self.positions)

    @classmethod
    def from_spec(cls, spec: TrackSpec) -> Track:
        """Build the arrays from a validated spec."""
        pos = np.array([[g.x, g.y, g.z] for g in spec.gates], dtype=np.float64)
        yaw = np.array([g.yaw for g in spec.gates], dtype=np.float64)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.zeros((len(yaw), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1] = c, -s
        rot[:, 1, 0], rot[:, 1, 1] = s, c
        rot[:, 2, 2] = 1.0
        h = spec.gate.opening / 2.0
        local = np.array([[0, h, h], [0, -h, h], [0, -h, -h], [0, h, -h]], dtype=np.float64)
        corners = pos[:, None, :] + np.einsum("gij,kj->gki", rot, local)
        return cls(
            name=spec.name,
            positions=pos,
            yaws=yaw,
            rotations=rot,
            normals=rot[:, :, 0].copy(),
            corners=corners,
            geometry=spec.gate.model_copy(),
            frame_ids=_distinct_frames(pos, yaw),
            point_mass_bound_s=spec.point_mass_bound_s,
            reference_laps=tuple(spec.reference_laps),
        )

    def to_gate_frame(self, gate: int, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) in the frame of gate `gate`: R_gᵀ (p − p_g)."""
        return (np.asarray(points) - self.positions[gate]) @ self.rotations[gate]


def _distinct_frames(pos: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Indices of gates with distinct physical frames (same centre and plane ⇒ same frame)."""
    keep: list[int] = []
    for i in range(len(pos)):
        same = any(
            np.allclose(pos[i], pos[j], atol=1e-6) and abs(math.sin(yaw[i] - yaw[j])) < 1e-3 for j in keep
        )
        if not same:
            keep.append(i)
    return np.array(keep, dtype=np.int64)


def track_search_path() -> list[Path]:
    """Folders searched for a track given by name: $RACELAB_TRACKS (os.pathsep-separated), then
    `./experiments/tracks`, then the repository's `experiments/tracks`.
    """
    extra = [Path(p) for p in os.environ.get("RACELAB_TRACKS", "").split(os.pathsep) if p]
    return [*extra, Path.cwd() / "experiments" / "tracks", _REPO_TRACKS]


def available_tracks() -> list[str]:
    """Names of all track files found on the search path."""
    names = {p.stem for d in track_search_path() if d.is_dir() for p in d.glob("*.yaml")}
    return sorted(names)


def resolve_track_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A track name (looked up on the search path) or a path to a YAML file → the file's path."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml") or candidate.exists():
        if not candidate.is_file():
            raise TrackError(f"track file {candidate} does not exist")
        return candidate
    for folder in track_search_path():
        path = folder / f"{name_or_path}.yaml"
        if path.is_file():
            return path
    raise TrackError(
        f"unknown track {str(name_or_path)!r}; available: {', '.join(available_tracks()) or 'none'} "
        f"(searched {', '.join(dict.fromkeys(str(p) for p in track_search_path()))})"
    )


def yaml_problem(exc: yaml.YAMLError) -> str:
    """A YAML error in one line: what is wrong and where (line, column)."""
    mark = getattr(exc, "problem_mark", None)
    what = " ".join(str(getattr(exc, "problem", None) or exc).split())
    return what + (f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else "")


def load_track(name_or_path: str | os.PathLike[str]) -> Track:
    """Load and validate a track file; errors name the file and the offending key."""
    path = resolve_track_path(name_or_path)
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise TrackError(f"{path}: not valid YAML: {yaml_problem(exc)}") from exc
    if not isinstance(raw, dict):
        raise TrackError(f"{path}: expected a mapping with keys name, gates (got {type(raw).__name__})")
    raw.setdefault("name", path.stem)
    try:
        spec = TrackSpec.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
        )
        raise TrackError(f"{path}: {problems}") from exc
    return Track.from_spec(spec)
