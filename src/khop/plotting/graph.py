"""The graph figure of a run: the communication graph, one agent's k-hop set, the task edges.

The highlighted agent ``a`` (chosen, or :func:`khop.plotting.structure.telling_agent`)
and every other agent are coloured by their hop distance from ``a``: ``a``
itself black, its neighbours (1 hop, who relay the true states) blue, and
the agents 2..k hops away, the k-hop set whose states ``a`` estimates, in
warm colours one per hop; agents beyond k hops are light grey.  Dashed red
curves are the task edges that need estimates (those outside the
communication graph), thicker at ``a``.

Up to :data:`GRAPH_NODES` agents the whole graph is drawn (the layout:
classical MDS of hop distances up to :data:`_MDS_NODES` agents, else networkx's spring;
nodes in agent order).  Above, the graph is no hairball but histograms:
the agents' degrees and every agent's hop distance from ``a``, and below
them ``a``'s own k-hop neighbourhood drawn as a graph when it has at most
:data:`GRAPH_NODES` agents.
"""

from __future__ import annotations

import numpy as np

from khop.errors import KhopInputError
from khop.plotting.common import DPI
from khop.plotting.reads import RunReads
from khop.plotting.structure import RunStructure, _adjacency, hops_from, telling_agent

__all__ = ["GRAPH_NODES", "hop_colors", "plot_run_graph"]

#: Above this many agents, the graph is drawn as histograms and one neighbourhood.
GRAPH_NODES = 150
#: Up to this many agents the layout is classical MDS of the hop distances (steady, and a
#: path drawn straight), else spring's.
_MDS_NODES = 60
#: Node labels are written up to this many agents.
_LABEL_NODES = 40
#: Points per drawn task-edge curve.
_CURVE_POINTS = 16


def hop_colors(hops: np.ndarray, k: int) -> np.ndarray:
    """The colour of each hop distance, as the graph figure draws it.

    Parameters
    ----------
    hops : ndarray of int, shape (m,)
        -1 for unreachable.
    k : int

    Returns
    -------
    ndarray, shape (m, 4)
        RGBA: 0 black, 1 blue, 2..k along ``autumn`` (the k-hop set), else light grey.
    """
    from matplotlib import colormaps
    from matplotlib.colors import to_rgba

    hops = np.asarray(hops)
    out = np.tile(to_rgba("0.82"), (len(hops), 1))
    out[hops == 0] = to_rgba("k")
    out[hops == 1] = to_rgba("tab:blue")
    warm = colormaps["autumn"]
    for h in range(2, k + 1):
        # Red at 2 hops to yellow at k: the further, the lighter.
        out[hops == h] = warm(0.0 if k == 2 else 0.75 * (h - 2) / (k - 2))
    return out


def _hop_words(h: int, k: int) -> str:
    return {0: "the agent", 1: "1 hop (neighbours)"}.get(h, f"{h} hops (estimated)")


def _curves(pos: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Each edge as a shallow arc from ``pos[i]`` to ``pos[j]``, shape (m, _CURVE_POINTS, 2).

    Arcs, not chords: on a path laid out straight, a task edge's chord would
    hide under the communication edges it spans.
    """
    p0, p1 = pos[edges[:, 0]], pos[edges[:, 1]]
    d = p1 - p0
    normal = np.column_stack([-d[:, 1], d[:, 0]])
    s = np.linspace(0.0, 1.0, _CURVE_POINTS)[None, :, None]
    bulge = (4 * s * (1 - s)) * 0.18 * normal[:, None, :]
    return p0[:, None, :] + s * d[:, None, :] + bulge


def _mds_layout(d: np.ndarray) -> np.ndarray:
    """Positions, shape (m, 2): classical multidimensional scaling of hop distances ``d``.

    The top two eigenvectors of the double-centred squared distances (``d``,
    shape (m, m), all finite: a connected graph), scaled to [-1, 1].
    Deterministic, and without Kamada-Kawai's optimiser (whose first call,
    importing scipy.optimize, took 0.5 s of a 4-agent run).
    """
    m = len(d)
    centre = np.eye(m) - 1.0 / m
    values, vectors = np.linalg.eigh(-0.5 * centre @ (d**2) @ centre)
    xy = vectors[:, ::-1][:, :2] * np.sqrt(np.clip(values[::-1][:2], 0.0, None))
    xy /= max(float(np.abs(xy).max()), 1e-12)
    xy[:, xy[0] > 0] *= -1  # eigenvectors' signs are arbitrary: the first agent left, low
    return xy


def _layout(nodes: np.ndarray, comm: np.ndarray, n: int) -> np.ndarray:
    """Every agent's drawn position, shape (n, 2), set for ``nodes`` (ascending indices).

    Classical MDS up to :data:`_MDS_NODES` connected nodes; else networkx's
    spring layout (seeded), whose import the small graphs do without.
    """
    local = np.searchsorted(nodes, comm)  # the edges among nodes, renumbered 0..len-1
    xy = np.zeros((n, 2))
    if len(nodes) <= _MDS_NODES:
        from scipy.sparse.csgraph import shortest_path

        d = shortest_path(_adjacency(len(nodes), local), directed=False, unweighted=True)
        if np.isfinite(d).all():  # connected
            xy[nodes] = _mds_layout(d)
            return xy
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(range(len(nodes)))
    g.add_edges_from(local.tolist())
    pos = nx.spring_layout(g, seed=1)
    xy[nodes] = np.array([pos[i] for i in range(len(nodes))])
    return xy


def _draw_graph(ax, st: RunStructure, nodes, hops, agent: int, *, own: bool = False) -> None:
    """``nodes`` (agent indices, ascending) of the communication graph, coloured by ``hops``.

    Draws the communication edges among them (a LineCollection), the nodes
    (a scatter, in the order of ``nodes``) and the task edges needing
    estimates between them (dashed arcs, labelled ``"task edge needing
    estimates"``): with ``own``, only ``agent``'s, since those of a whole
    neighbourhood hide it.  Drawn with matplotlib itself: networkx's drawing
    imports pyplot, a third of a second of a small run.
    """
    from matplotlib.collections import LineCollection

    inside = np.zeros(st.n, dtype=bool)
    inside[nodes] = True
    comm = st.comm[inside[st.comm].all(axis=1)]
    xy = _layout(nodes, comm, st.n)
    k = st.k or 1
    ax.add_collection(
        LineCollection(xy[comm], colors="0.55", linewidths=1.2, zorder=1,
                       label="communication edge")
    )  # fmt: skip
    ax.scatter(
        xy[nodes, 0], xy[nodes, 1], s=160 if len(nodes) <= _LABEL_NODES else 40,
        c=hop_colors(hops[nodes], k), edgecolors="k", linewidths=0.5, zorder=3, label="agent",
    )  # fmt: skip
    if st.task is not None:
        keep = st.needs_estimates & inside[st.task].all(axis=1)
        if own:
            keep &= np.any(st.task == agent, axis=1)
        task = st.task[keep]
        if len(task):
            at_a = np.any(task == agent, axis=1)
            ax.add_collection(
                LineCollection(
                    _curves(xy, task),
                    colors="tab:red",
                    linestyles=(0, (4, 2)),
                    alpha=0.85,
                    linewidths=np.where(at_a, 2.2, 1.0),
                    zorder=2,
                    label="task edge needing estimates",
                )
            )
    if len(nodes) <= _LABEL_NODES:
        white = {i: "w" if hops[i] in (0, 1) else "k" for i in nodes.tolist()}
        for i in nodes.tolist():
            ax.annotate(
                str(st.labels[i]),
                xy[i],
                ha="center",
                va="center",
                fontsize=7,
                color=white[i],
                zorder=4,
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_axis_off()
    _hop_legend(ax, hops[nodes], k, st.labels[agent])


def _hop_legend(ax, hops, k: int, label) -> None:
    from matplotlib.lines import Line2D

    present = sorted({int(h) for h in hops.tolist()})
    handles = []
    for h in [h for h in present if 0 <= h <= k]:
        words = f"agent {label}" if h == 0 else _hop_words(h, k)
        color = hop_colors(np.array([h]), k)[0]
        handles.append(Line2D([], [], ls="", marker="o", mfc=color, mec="k", label=words))
    if any(h > k or h < 0 for h in present):
        color = hop_colors(np.array([k + 1]), k)[0]
        handles.append(Line2D([], [], ls="", marker="o", mfc=color, mec="k", label=f"> {k} hops"))
    handles.append(Line2D([], [], color="0.55", lw=1.2, label="communication edge"))
    handles.append(
        Line2D([], [], color="tab:red", lw=1.2, ls=(0, (4, 2)), label="task edge needing estimates")
    )
    ax.legend(
        handles=handles,
        fontsize="small",
        loc="upper left",
        bbox_to_anchor=(1.0, 1.0),
        frameon=False,
    )


def plot_run_graph(ds, *, reads: RunReads | None = None, agent=None):
    """The communication graph with one agent's k-hop set highlighted by hop distance.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset with its edges (``comm_edge_source``, ...:
        :mod:`khop.plotting.structure`).
    reads : RunReads, optional
        ``ds`` read once for every figure (:func:`khop.plotting.run.plot_run`).
    agent : label, optional
        The agent highlighted; by default the one with the most task edges
        that need estimates (:func:`khop.plotting.structure.telling_agent`).

    Returns
    -------
    Figure
        Up to :data:`GRAPH_NODES` agents one axes (gid ``"graph"``) with every
        agent drawn (a scatter labelled ``"agent"``, in agent order, each
        node's face the :func:`hop_colors` of its hop distance).  Above,
        axes ``"degree"`` and ``"hops"`` (step histograms, each its
        ``patches[0]``: counts per degree, per hop distance from ``agent``) and
        ``"neighbourhood"`` (the agents within k hops of ``agent``,
        ascending, drawn alike; a note instead when they are more than
        :data:`GRAPH_NODES`).

    Raises
    ------
    KhopInputError
        If the Dataset has no communication edges (a file of an older
        khop), or ``agent`` is not one of its agents.
    """
    reads = RunReads(ds) if reads is None else reads
    st = reads.structure()
    if st.comm is None:
        raise KhopInputError(
            "the graph figure needs the run's communication edges (comm_edge_source, "
            "comm_edge_target), which this results file does not hold: run it again"
        )
    a = telling_agent(st) if agent is None else st.index_of(agent)
    hops = hops_from(st.n, st.comm, a)
    k = st.k or 1
    label = st.labels[a]
    needing = int(st.needs_estimates.sum()) if st.needs_estimates is not None else 0
    if ds.attrs.get("scheme") == "predecessor":  # its estimators: the closed k-hop ball
        estimated = int(np.count_nonzero((hops >= 1) & (hops <= k)))
        span = f"within {k} hops"
    else:
        estimated = int(np.count_nonzero((hops >= 2) & (hops <= k)))
        span = f"2..{k} hops away"
    tasks = "" if st.task is None else f"; {needing} of {len(st.task)} task edges need estimates"
    name = ds.attrs.get("scenario_name", "")
    head = f"Communication graph ({name}): n = {st.n}, k = {k}{tasks}"
    why = (
        "chosen"
        if agent is not None
        else ("most task edges needing estimates" if needing else "largest degree")
    )
    focus = f"agent {label} ({why}) estimates {estimated} agents {span}"
    if st.n <= GRAPH_NODES:
        fig = _blank(5.2, 7.5)
        ax = fig.add_axes(_box(fig, top=0.85, bottom=0.15, right=2.2))
        ax.set_gid("graph")
        _draw_graph(ax, st, np.arange(st.n), hops, a)
        fig.suptitle(f"{head}\n{focus}")
        return fig
    fig = _blank(7.9, 7.5)
    w, h = fig.get_size_inches()
    top = fig.add_gridspec(
        1, 2, left=0.85 / w, right=1 - 0.2 / w, bottom=1 - 3.3 / h, top=1 - 0.95 / h, wspace=0.3
    )
    deg_ax, hop_ax = fig.add_subplot(top[0, 0]), fig.add_subplot(top[0, 1])
    degree = np.bincount(st.comm.ravel(), minlength=st.n)
    counts = np.bincount(degree)
    # One step patch per histogram, not a patch per bar: a bar costs as much as a line.
    deg_ax.stairs(counts, np.arange(len(counts) + 1) - 0.5, fill=True, color="0.55", label="degree")
    deg_ax.set_gid("degree")
    deg_ax.set_xlabel("degree (communication neighbours)")
    deg_ax.set_ylabel("agents")
    deg_ax.set_title(f"degrees of {st.n} agents (mean {degree.mean():.3g})", fontsize="small", y=1)
    per_hop = np.bincount(hops[hops >= 0])
    edges = np.arange(len(per_hop) + 1) - 0.5
    hop_ax.stairs(
        per_hop, edges, fill=True, color=hop_colors(np.array([k + 1]), k)[0], label="hops"
    )
    near = min(k + 1, len(per_hop))
    # The agent, its neighbours and its k-hop set in their own colours, over the grey.
    hop_ax.bar(
        np.arange(near),
        per_hop[:near],
        width=1.0,
        color=hop_colors(np.arange(near), k),
        edgecolor="k",
        lw=0.4,
    )
    hop_ax.set_gid("hops")
    hop_ax.set_xlabel(f"hops from agent {label}")
    hop_ax.set_title(
        f"hop distances from agent {label} (2..{k}: its k-hop set)", fontsize="small", y=1
    )
    for ax in (deg_ax, hop_ax):
        ax.grid(alpha=0.3, axis="y")
    ball = np.flatnonzero((hops >= 0) & (hops <= k))
    nb = fig.add_axes(_box(fig, top=4.05, bottom=0.15, right=2.2))
    nb.set_gid("neighbourhood")
    if len(ball) <= GRAPH_NODES:
        _draw_graph(nb, st, ball, hops, a, own=True)
        nb.set_title(
            f"agent {label}'s neighbourhood: the {len(ball)} agents within {k} hops and its "
            "task edges",
            fontsize="small",
            y=1,
        )
    else:
        nb.set_axis_off()
        nb.text(
            0.5,
            0.5,
            f"agent {label}'s {len(ball)} agents within {k} hops: too many to draw",
            ha="center",
            va="center",
            transform=nb.transAxes,
        )
    fig.suptitle(f"{head}\n{focus}")
    return fig


def _blank(height: float, width: float):
    """An empty figure at :data:`DPI` with an Agg canvas and no layout engine."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="none")
    FigureCanvasAgg(fig)
    return fig


def _box(fig, *, top: float, bottom: float, right: float, left: float = 0.2):
    """An axes rectangle in figure fractions, from its margins in inches."""
    w, h = fig.get_size_inches()
    return (left / w, bottom / h, (w - left - right) / w, (h - top - bottom) / h)
