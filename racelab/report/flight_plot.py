"""The flown path of an evaluation (`platform eval --plot`): top and side views with the gates drawn.

Reads the trajectory file `platform eval` writes (eval-<protocol>.npz: positions, velocities, pass steps,
dt, the track's name) and the track's gates (racelab.sim.track: positions, yaws, opening corners). The
path of the first recorded environment is coloured by speed; every gate pass is a red dot, each pass of
gate 0 that starts or ends a flying lap a diamond, and a box lists the lap times.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from racelab.report.plots import png_bytes  # noqa: E402
from racelab.tasks.tracks import Track, load_track  # noqa: E402


def lap_marks(pass_steps: np.ndarray, num_gates: int, dt: float) -> list[tuple[int, float | None]]:
    """The steps of the passes of gate 0 that bound the flying laps (passes 1, N+1, 2N+1, 3N+1 of one env),
    each with the time of the lap it ends (None for the first); passes that did not happen are left out.
    """
    marks = []
    previous = None
    for k in range(0, len(pass_steps), num_gates):
        step = int(pass_steps[k])
        if step < 0:
            break
        marks.append((step, None if previous is None else (step - previous) * dt))
        previous = step
    return marks


def _segments(points: np.ndarray) -> np.ndarray:
    return np.stack([points[:-1], points[1:]], axis=1)


def _draw_gates(ax, track: Track, axes: tuple[int, int]) -> None:
    a, b = axes
    for g in range(track.num_gates):
        corners = track.corners[g][:, [a, b]]
        outline = np.vstack([corners, corners[:1]])
        ax.plot(outline[:, 0], outline[:, 1], color="black", lw=2.0, solid_capstyle="round", zorder=3)
        centre = track.positions[g][[a, b]]
        ax.annotate(str(g), centre, textcoords="offset points", xytext=(6, 6), fontsize=8, zorder=4)
        if axes == (0, 1):  # flight direction through the gate: −n
            d = -track.normals[g][[a, b]] * 0.6
            ax.annotate("", centre + d, centre, arrowprops={"arrowstyle": "->", "color": "0.4", "lw": 1.0}, zorder=3)


def plot_flight(trajectories: str | Path, out: str | Path, *, track: str | Track | None = None,
                env: int = 0, title: str | None = None) -> Path:
    """Write a PNG of the path flown by environment `env` of a trajectory file; returns its path.

    `track`: the track (name, YAML path or Track); default the one the file names.
    """
    data = np.load(trajectories, allow_pickle=False)
    pos = np.asarray(data["positions"])[:, env]  # (steps + 1, 3), NaN after the first episode ended
    vel = np.asarray(data["velocities"])[:, env]
    dt = float(data["dt"])
    if track is None:
        if "track" not in data.files:
            raise ValueError(f"{trajectories} names no track (written by an older `platform eval`): pass track=")
        track = str(data["track"])
    trk = track if isinstance(track, Track) else load_track(track)
    pass_steps = np.asarray(data["pass_steps"])[env] if "pass_steps" in data.files else np.zeros(0, dtype=int)

    marks = lap_marks(pass_steps, trk.num_gates, dt)
    alive = ~np.isnan(pos).any(axis=1)
    pos, speed = pos[alive], np.linalg.norm(vel[alive], axis=1)
    fig, (top, side) = plt.subplots(2, 1, figsize=(8, 8.5), gridspec_kw={"height_ratios": [2.2, 1]})
    norm = plt.Normalize(float(np.nanmin(speed)) if len(speed) else 0.0,
                         float(np.nanmax(speed)) if len(speed) else 1.0)
    line = None
    for ax, axes, label in ((top, (0, 1), "y [m]"), (side, (0, 2), "z [m]")):
        _draw_gates(ax, trk, axes)
        if len(pos) > 1:
            xy = pos[:, list(axes)]
            line = LineCollection(_segments(xy), cmap="viridis", norm=norm, linewidths=1.6, zorder=2)
            line.set_array(0.5 * (speed[:-1] + speed[1:]))
            ax.add_collection(line)
            passes = [int(s) for s in pass_steps if 0 <= s < len(pos)]
            if passes:
                p = pos[passes][:, list(axes)]
                ax.scatter(p[:, 0], p[:, 1], s=10, color="tab:red", zorder=5, linewidths=0)
            for step, _ in marks:
                if step < len(pos):
                    at = pos[step][list(axes)]
                    ax.scatter([at[0]], [at[1]], s=60, marker="D", facecolor="none", edgecolor="tab:red", zorder=6)
            ax.scatter([xy[0, 0]], [xy[0, 1]], s=40, marker="o", color="black", zorder=6)
        ax.set_xlabel("x [m]")
        ax.set_ylabel(label)
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.grid(True, alpha=0.3)
    laps = [lap for _, lap in marks if lap is not None]
    if marks:
        lines = [f"flying start t = {marks[0][0] * dt:.2f} s"] + [f"lap {i + 1}: {t:.2f} s" for i, t in enumerate(laps)]
        if laps:
            lines.append(f"{len(laps)} laps: {sum(laps):.2f} s")
        top.text(0.01, 0.99, "\n".join(lines), transform=top.transAxes, va="top", ha="left", fontsize=8,
                 color="tab:red", bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"})
    top.set_title(title or f"{trk.name}: top view (arrows: through each gate, ● start, ◇ lap marks)", fontsize=10)
    side.set_title("side view", fontsize=10)
    if line is not None:
        fig.colorbar(line, ax=[top, side], label="speed [m/s]", shrink=0.8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png_bytes(fig, dpi=100, bbox_inches="tight"))
    return out
