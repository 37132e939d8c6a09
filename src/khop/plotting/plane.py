"""The plane figure of a run: every agent's path, its start and end, and the edges at the end.

Paths are drawn in the plane of :func:`khop.plotting.structure.plane_axes`
(the first two state components; for double integrators the positions).
Up to :data:`PLANE_PATHS` agents, each recorded agent's path is a line of
its own colour from a hollow start marker to a filled end marker, with the
communication edges at the final time (solid grey) and the task edges
(dashed red) between the final positions; a formation's or flock's target
shape (its offsets, translated onto the final centroid) is overlaid.
Above, the final positions of every agent are drawn as a density (a 2-D
histogram) with the paths of a sample of :data:`PLANE_SAMPLE` recorded
agents over it, and no edges: tens of thousands of them are a hairball in
the plane, which the graph figure (:mod:`khop.plotting.graph`) draws apart.
"""

from __future__ import annotations

import numpy as np

from khop.plotting.common import _LEGEND_LIMIT, _colors, _figure, decimate
from khop.plotting.reads import RunReads
from khop.plotting.structure import final_positions, plane_axes, target_shape

__all__ = ["PLANE_PATHS", "PLANE_SAMPLE", "plot_run_plane"]

#: Above this many agents, the plane draws a density and a sample of paths.
PLANE_PATHS = 200
#: How many recorded agents' paths the density of a large team carries.
PLANE_SAMPLE = 40
#: Bins per side of the density of final positions, at most.
_DENSITY_BINS = 100
#: Samples per path at most: min and max kept per bucket (:func:`decimate`).
_PATH_POINTS = 600
#: The colour of the task edges, which no agent colour takes.
_TASK_COLOR = "tab:red"


def _paths(t, x) -> list[np.ndarray]:
    """Each column's path through the plane, thinned to :data:`_PATH_POINTS` samples.

    Parameters
    ----------
    t : ndarray, shape (n_time,)
    x : ndarray, shape (n_time, m, 2)

    Returns
    -------
    list of ndarray, each shape (s, 2)
        The first and last samples kept: a path ends where its agent ends.
    """
    if len(t) <= _PATH_POINTS:
        return list(np.ascontiguousarray(x.transpose(1, 0, 2)))
    out = []
    for j in range(x.shape[1]):
        _, pa, pb = decimate(t, x[:, j, 0], x[:, j, 1], max_points=_PATH_POINTS)
        out.append(np.column_stack([pa, pb]))
    return out


def _path_colors(n: int) -> list:
    """``n`` agent colours that leave out the task edges' red (tab10's fourth) up to nine."""
    if n > 9:
        return _colors(n)
    return [c for i, c in enumerate(_colors(10)) if i != 3][:n]


def _edge_segments(p, edges, keep=None) -> np.ndarray:
    """Segments ``p[i] -> p[j]`` of ``edges`` (rows ``keep``), leaving out unknown ends.

    Returns
    -------
    ndarray, shape (m, 2, 2)
    """
    if edges is None or len(edges) == 0:
        return np.zeros((0, 2, 2))
    e = edges if keep is None else edges[keep]
    seg = p[e]
    return seg[np.all(np.isfinite(seg), axis=(1, 2))]


def plot_run_plane(ds, *, reads: RunReads | None = None):
    """Every agent's path in the plane, with start and end, and the edges at the final time.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`khop.plotting.common.REQUIRED`, plus
        ``x_final`` and the edge variables where the file has them:
        :mod:`khop.plotting.structure`).
    reads : RunReads, optional
        ``ds`` read once for every figure (:func:`khop.plotting.run.plot_run`).

    Returns
    -------
    Figure
        ``axes[0]``, with equal scales (a large team's colour bar is
        ``axes[1]``).  Collections by label: ``"path"`` (a
        LineCollection, one path per drawn agent), ``"start"`` and ``"end"``
        (scatters at the first and the final positions), ``"communication
        edge"`` and ``"task edge"`` (LineCollections at the final
        positions), ``"target shape"`` (a formation's offsets) and, for a
        large team, ``"final positions"`` (an image, agents per bin).

    Raises
    ------
    KhopInputError
        For states of one component.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.colors import to_rgba, to_rgba_array

    reads = RunReads(ds) if reads is None else reads
    st = reads.structure()
    a, b, xlabel, ylabel = plane_axes(ds, st.scenario)
    t = reads.values("time")
    _, labels, index = reads.recorded()
    n = ds.sizes["agent"]
    p, known = final_positions(ds, reads, a, b)
    large = n > PLANE_PATHS
    if large:
        # Evenly over the recorded agents: the sample spans the team's order.
        pick = np.unique(np.linspace(0, len(labels) - 1, min(PLANE_SAMPLE, len(labels))).round())
        shown = pick.astype(int)
    else:
        shown = np.arange(len(labels))
    x = ds["x"].isel({ds["x"].dims[1]: shown, "component": [a, b]}).values
    agents = index[shown]
    fig, axes = _figure(1, height=5.6, width=7.5, right=2.3, top=0.55, bottom=0.55)
    ax = axes[0, 0]
    colors = _path_colors(len(shown)) if not large else ["tab:blue"] * len(shown)
    if large and known.any():
        _density(ax, p[known])
    ax.add_collection(
        LineCollection(_paths(t, x), colors=colors, linewidths=1.0, alpha=0.8, label="path")
    )
    # Starts hollow, ends filled: the direction of every path at a glance.
    ax.scatter(
        x[0, :, 0],
        x[0, :, 1],
        s=22,
        facecolors="none",
        edgecolors=colors,
        lw=1.0,
        label="start",
        zorder=3,
    )
    # Every known final position (the sample's only, for a large team), in its path's colour.
    ends = agents if large else np.flatnonzero(known)
    rgba = np.tile(to_rgba("0.45"), (n, 1))
    rgba[agents] = to_rgba_array(colors)
    ax.scatter(
        p[ends, 0], p[ends, 1], s=26, c=rgba[ends], edgecolors="k", lw=0.5, label="end", zorder=4
    )
    # Edges at the final time, for a small team only: a large team's are a hairball
    # in the plane (the graph figure draws them apart).
    keep_c = keep_t = np.zeros(0, dtype=int) if large else None
    comm = _edge_segments(p, st.comm, keep_c)
    task = _edge_segments(p, st.task, keep_t)
    if len(comm):
        ax.add_collection(
            LineCollection(
                comm, colors="0.55", linewidths=1.1, zorder=1, label="communication edge"
            )
        )
    if len(task):
        ax.add_collection(
            LineCollection(
                task,
                colors=_TASK_COLOR,
                linewidths=1.0,
                linestyles=(0, (4, 3)),
                alpha=0.8,
                zorder=2,
                label="task edge",
            )
        )
    c = target_shape(st, ds.sizes["component"])
    if c is not None and np.any(c[:, [a, b]]) and known.any():
        # A formation is defined up to a translation: its shape about the final centroid.
        cab = c[:, [a, b]]
        target = cab + np.mean(p[known] - cab[known], axis=0)
        ax.scatter(
            target[:, 0],
            target[:, 1],
            marker="s",
            s=4 if large else 60,
            facecolors="none" if not large else "0.2",
            edgecolors="k",
            lw=0.8,
            zorder=2,
            label="target shape",
        )
    if not large and len(shown) <= _LEGEND_LIMIT:
        for j, lab in enumerate(labels[shown].tolist()):
            ax.annotate(
                str(lab),
                x[0, j],
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=8,
                color=colors[j],
            )
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    name = ds.attrs.get("scenario_name", "")
    when = f"edges at t = {float(t[-1]):.3g} s"
    span = float(np.nanmax(np.ptp(x.reshape(-1, 2), axis=0))) if x.size else 0.0
    if len(comm) and np.max(np.linalg.norm(comm[:, 1] - comm[:, 0], axis=1)) < 1e-3 * span:
        when += " (shrunk to the agreement point)"
    if large:
        whose = "all" if known.all() else f"the {int(known.sum())} recorded"
        what = f"paths of {len(shown)} of {n} agents over the density of {whose} final positions"
        when = "edges: see the graph figure"
    elif len(labels) < n:
        what = f"paths of the {len(labels)} recorded of {n} agents"
    else:
        what = f"paths of {n} agents"
    fig.suptitle(f"The plane ({name}): {what}\nstart hollow, end filled; {when}")
    return fig


def _density(ax, p) -> None:
    """Final positions ``p`` (shape (m, 2)) as a 2-D histogram, empty bins left white."""
    # About four agents a bin on average, between 10 and _DENSITY_BINS a side.
    bins = int(np.clip(np.sqrt(len(p) / 4), 10, _DENSITY_BINS))
    lo, hi = p.min(axis=0), p.max(axis=0)
    span = np.maximum(hi - lo, 1e-9 * np.maximum(1.0, np.abs(hi)))  # a consensus: one point
    lo, hi = lo - 0.02 * span, hi + 0.02 * span
    counts, xe, ye = np.histogram2d(
        p[:, 0], p[:, 1], bins=bins, range=[(lo[0], hi[0]), (lo[1], hi[1])]
    )
    image = ax.imshow(
        np.ma.masked_equal(counts.T, 0),
        extent=(xe[0], xe[-1], ye[0], ye[-1]),
        origin="lower",
        cmap="Greys",
        vmin=0.5,
        vmax=max(1.0, counts.max()),
        aspect="auto",
        interpolation="nearest",
        alpha=0.75,
        zorder=0,
        label="final positions",
    )
    # In the right margin, below the legend: the fixed layout has no room to take from the axes.
    box = ax.get_position()
    fig = ax.figure
    w, _ = fig.get_size_inches()
    cax = fig.add_axes((box.x1 + 0.3 / w, box.y0, 0.14 / w, 0.4 * box.height))
    cbar = fig.colorbar(image, cax=cax)
    cbar.set_label("agents per bin at the end", fontsize="small")
    cax.tick_params(labelsize="small")
