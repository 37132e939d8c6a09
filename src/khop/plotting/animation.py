"""Animations of a run: agents moving in the plane with their communication and task edges.

Communication edges are drawn solid grey, task edges dashed in colour, so a
task edge that the observers serve (one outside the communication graph)
shows as a dashed line with no solid line under it.  Positions are the first
two state components, or for the double integrator (``x = [position,
velocity]``) the first two position components.

GIFs are written with matplotlib's ``PillowWriter`` (Pillow comes with
matplotlib); MP4s with ``FFMpegWriter``, only where ``ffmpeg`` is on the
path.  Frames are subsampled to about ``fps * duration`` so that a long run
still gives a GIF of a few seconds and modest size.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from khop.errors import KhopInputError
from khop.results.files import atomic_write

__all__ = ["animate", "frame_indices", "position_components"]

#: Formats by file suffix.
FORMATS = (".gif", ".mp4")


def position_components(model) -> tuple[int, int]:
    """The two state components drawn as a position in the plane.

    Parameters
    ----------
    model : Team
        Its ``positions`` (``N / 2`` for second-order agents), ``dim`` and ``name``.

    Returns
    -------
    tuple of int
        ``(0, 1)``: the first two components; for the double integrator these
        are the first two of its ``dim / 2`` position components.

    Raises
    ------
    KhopInputError
        If the positions have fewer than two components.
    """
    positions = model.positions
    if positions < 2:
        what = f"model {model.name} with dim = {model.dim}"
        raise KhopInputError(
            f"--animate needs positions in the plane, but {what} has {positions}-D positions"
        )
    return (0, 1)


def frame_indices(n_samples: int, frames: int) -> np.ndarray:
    """At most ``frames`` sample indices, evenly spaced in time, first and last included."""
    if n_samples <= frames:
        return np.arange(n_samples)
    return np.unique(np.round(np.linspace(0, n_samples - 1, frames)).astype(int))


def animate(
    result,
    path: str | Path,
    *,
    fps: int = 15,
    duration: float = 5.0,
    trails: bool = True,
    dpi: int = 80,
) -> Path:
    """Write an animation of the agents moving in the plane.

    Parameters
    ----------
    result : SimulationResult
    path : str or Path
        Ends in ``.gif`` or ``.mp4``.
    fps : int
        Frames per second of the file.
    duration : float
        Target length in seconds: the run is subsampled to about ``fps *
        duration`` frames, evenly spaced in time.
    trails : bool
        Draw each agent's path so far.
    dpi : int
        With the 5 x 5 inch figure, ``dpi = 80`` gives 400 x 400 pixels.

    Returns
    -------
    Path
        The file written (atomically: a failed write leaves nothing).

    Raises
    ------
    KhopInputError
        For positions that are not at least 2-D, an unknown suffix,
        ``.mp4`` without ffmpeg, or a run that recorded some agents only.
    """
    from matplotlib import animation
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise KhopInputError(
            f"{path}: cannot write an animation as {suffix or 'a file without suffix'!r}; "
            f"use {' or '.join(FORMATS)}"
        )
    if suffix == ".mp4" and not animation.FFMpegWriter.isAvailable():
        raise KhopInputError(f"{path}: writing MP4 needs ffmpeg on the path; write a .gif instead")
    if not (isinstance(fps, int) and fps > 0) or not duration > 0:
        raise KhopInputError(f"animation fps = {fps!r} and duration = {duration!r} must be > 0")
    a, b = position_components(result.system.team)
    if result.trajectory.agents is not None:
        raise KhopInputError(
            f"an animation draws every agent, but this run recorded the states of "
            f"{len(result.trajectory.agents)} of {result.system.network.n} agents "
            "([output] max_bytes); raise max_bytes or [simulation] record_every"
        )
    t = result.t
    pos = np.asarray(result.trajectory.x)[:, :, [a, b]]  # (n_samples, n, 2)
    idx = frame_indices(len(t), max(2, int(round(fps * duration))))
    network = result.system.structure.network
    comm = network.edges
    task = result.system.controller.task_edges
    labels = network.labels
    n = len(labels)

    # A fixed layout: a layout engine would be re-run on every frame.
    fig = Figure(figsize=(5, 5))
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.16, top=0.93)
    ax = fig.subplots()
    # Limits over every sample, so that the trails stay inside.
    lo, hi = pos.min(axis=(0, 1)), pos.max(axis=(0, 1))
    pad = 0.08 * max(float(np.max(hi - lo)), 1e-9)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.grid(alpha=0.25)
    team = result.system.team
    sub = "position" if team.positions < team.dim else "x"
    ax.set_xlabel(f"{sub} component {a + 1}")
    ax.set_ylabel(f"{sub} component {b + 1}")

    from matplotlib import colormaps

    # Agent colours leave out red, the colour of the task edges.
    if n <= 9:
        colors = [colormaps["tab10"](i) for i in range(10) if i != 3][:n]
    else:
        colors = [colormaps["viridis"](i / max(1, n - 1)) for i in range(n)]
    comm_lines = LineCollection([], colors="0.55", linewidths=1.6, zorder=1)
    task_lines = LineCollection(
        [], colors="tab:red", linewidths=1.2, linestyles=(0, (4, 3)), alpha=0.8, zorder=2
    )
    ax.add_collection(comm_lines)
    ax.add_collection(task_lines)
    trail_lines = [
        ax.plot([], [], color=colors[i], lw=0.9, alpha=0.45, zorder=0)[0] if trails else None
        for i in range(n)
    ]
    dots = ax.scatter(pos[0, :, 0], pos[0, :, 1], c=colors, s=60, zorder=3, edgecolors="k")
    names = (
        [
            ax.annotate(str(lab), pos[0, i], xytext=(5, 5), textcoords="offset points", fontsize=9)
            for i, lab in enumerate(labels)
        ]
        if n <= 30
        else []
    )
    # Below the axes, where it cannot hide an agent.
    fig.legend(
        handles=[
            Line2D([], [], color="0.55", lw=1.6, label="communication edge"),
            Line2D([], [], color="tab:red", lw=1.2, ls=(0, (4, 3)), label="task edge"),
        ],
        loc="lower center",
        ncols=2,
        fontsize="small",
        frameon=False,
    )
    title = ax.set_title("")
    name = result.scenario.name

    def draw(k: int) -> None:
        p = pos[k]
        comm_lines.set_segments(p[comm])
        task_lines.set_segments(p[task])
        dots.set_offsets(p)
        for i, text in enumerate(names):
            text.xy = p[i]
        if trails:
            for i, line in enumerate(trail_lines):
                line.set_data(pos[: k + 1, i, 0], pos[: k + 1, i, 1])
        title.set_text(f"{name}   t = {t[k]:.2f} s")

    writer = (
        animation.PillowWriter(fps=fps)
        if suffix == ".gif"
        else animation.FFMpegWriter(fps=fps, codec="h264", extra_args=["-pix_fmt", "yuv420p"])
    )

    def write(tmp: Path) -> None:
        # The writers pick the format from the suffix, which atomic_write's
        # temporary name lacks: render beside it under the real suffix, then move.
        staged = tmp.with_name(tmp.name + suffix)
        try:
            with writer.saving(fig, str(staged), dpi):
                for k in idx:
                    draw(k)
                    writer.grab_frame()
            os.replace(staged, tmp)
        finally:
            if staged.exists():
                staged.unlink()

    atomic_write(path, write)
    return path
