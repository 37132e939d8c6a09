"""What the plane and graph figures read of a run: its edges, final states and scenario.

A run's Dataset holds the communication edges (``comm_edge_source``,
``comm_edge_target``), the controller's task edges (``task_edge_source``,
``task_edge_target``), both as agent indices along ``agent``, and every
agent's state at the last sample (``x_final``, shape (agent, component)),
even when ``x`` lies along ``recorded_agent``.  Files written before those
variables existed lack them: :func:`run_structure` then says so (``None``)
and the figures fall back (the plane from ``x``'s last sample of the
recorded agents, no edges; no graph figure).

:func:`telling_agent` is the agent the graph figure highlights when none is
chosen; :func:`hops_from` its hop distances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError

__all__ = ["RunStructure", "hops_from", "run_structure", "telling_agent"]


@dataclass(frozen=True, eq=False)
class RunStructure:
    """The graphs and the scenario of a run, as the plane and graph figures draw them.

    Attributes
    ----------
    labels : ndarray, shape (n,)
        The agents' labels, in index order.
    comm : ndarray of int, shape (m, 2), or None
        Communication edges as agent indices, ``i < j``; None for a file without them.
    task : ndarray of int, shape (m_T, 2), or None
        Task edges as agent indices, each sorted (``i < j``: the figures draw
        them undirected); None for a file without them.
    needs_estimates : ndarray of bool, shape (m_T,), or None
        Whether each task edge lies outside the communication graph, so that
        its ends' laws use estimates (pairs 2..k hops apart).
    k : int or None
    objective : str
        The controller's type ("consensus", "formation", ...), or "".
    scenario : Scenario or None
        Parsed from the ``scenario`` attribute; None if absent or unreadable.
    """

    labels: np.ndarray
    comm: np.ndarray | None
    task: np.ndarray | None
    needs_estimates: np.ndarray | None
    k: int | None
    objective: str
    scenario: object | None

    @property
    def n(self) -> int:
        return len(self.labels)

    def index_of(self, label) -> int:
        """The index of the agent ``label`` (``"3"`` finds the int label 3, as the CLI gives it).

        Raises
        ------
        KhopInputError
            If no agent has that label.
        """
        labels = self.labels.tolist()
        for i, lab in enumerate(labels):
            if lab == label or str(lab) == str(label):
                return i
        shown = ", ".join(str(v) for v in labels[:6]) + (", ..." if len(labels) > 6 else "")
        raise KhopInputError(f"agent {label!r} is not in this run (its agents: {shown})")


def _edges(ds, stem: str) -> np.ndarray | None:
    """``ds``'s ``<stem>_source``, ``<stem>_target`` as an (m, 2) int array, or None."""
    src, dst = f"{stem}_source", f"{stem}_target"
    if src not in ds.variables or dst not in ds.variables:
        return None
    e = np.stack([ds[src].values, ds[dst].values], axis=1).astype(np.int64).reshape(-1, 2)
    return np.sort(e, axis=1)


def run_structure(ds) -> RunStructure:
    """The :class:`RunStructure` of a run's Dataset, with ``None`` where the file lacks a part.

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    RunStructure
    """
    labels = ds["agent"].values
    n = len(labels)
    comm, task = _edges(ds, "comm_edge"), _edges(ds, "task_edge")
    needs = None
    if task is not None:
        if comm is None:
            needs = np.ones(len(task), dtype=bool)
        else:
            # One key per undirected edge: membership of every task edge in one sorted look-up.
            needs = ~np.isin(task[:, 0] * n + task[:, 1], comm[:, 0] * n + comm[:, 1])
    scenario = None
    text = ds.attrs.get("scenario")
    if text:
        from khop.scenario.spec import parse_scenario

        try:
            scenario = parse_scenario(str(text), source="results.nc")
        except KhopInputError:
            scenario = None  # a file of another version: draw without it
    k = ds.attrs.get("k")
    return RunStructure(
        labels=labels,
        comm=comm,
        task=task,
        needs_estimates=needs,
        k=None if k is None else int(k),
        objective=str(ds.attrs.get("objective", "")),
        scenario=scenario,
    )


def _adjacency(n: int, edges: np.ndarray):
    import scipy.sparse as sp

    ones = np.ones(len(edges), dtype=np.int8)
    a = sp.coo_array((ones, (edges[:, 0], edges[:, 1])), shape=(n, n))
    return (a + a.T).tocsr()


def hops_from(n: int, comm: np.ndarray, agent: int) -> np.ndarray:
    """Every agent's hop distance from ``agent`` on the communication graph.

    Parameters
    ----------
    n : int
    comm : ndarray of int, shape (m, 2)
    agent : int

    Returns
    -------
    ndarray of int, shape (n,)
        0 for ``agent``, 1 for its neighbours, ...; -1 for an agent it cannot reach.
    """
    from scipy.sparse import csgraph

    d = csgraph.shortest_path(
        _adjacency(n, comm), directed=False, unweighted=True, indices=int(agent)
    )
    out = np.full(n, -1, dtype=np.int64)
    reached = np.isfinite(d)
    out[reached] = d[reached].astype(np.int64)
    return out


def telling_agent(st: RunStructure) -> int:
    """The agent the graph figure highlights when none is chosen.

    The agent with the most task edges that need estimates (task partners
    2..k hops away, which its control law sees only through its
    observers); ties go to the larger communication degree, then to the
    first in agent order.  Without such task edges, the agent of largest
    degree.

    Parameters
    ----------
    st : RunStructure
        With ``comm`` set.

    Returns
    -------
    int
        An agent index.
    """
    n = st.n
    degree = np.bincount(st.comm.ravel(), minlength=n) if st.comm is not None else np.zeros(n)
    served = np.zeros(n, dtype=np.int64)
    if st.task is not None and st.needs_estimates is not None:
        served = np.bincount(st.task[st.needs_estimates].ravel(), minlength=n)
    # lexsort: the last key first; the index breaks the remaining ties (stable).
    order = np.lexsort((np.arange(n), -degree, -served))
    return int(order[0])


def final_positions(ds, reads, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's final position in the plane ``(a, b)``, and which are known.

    Parameters
    ----------
    ds : xarray.Dataset
    reads : RunReads
    a, b : int
        The state components drawn.

    Returns
    -------
    positions : ndarray, shape (n, 2)
        ``x_final[:, [a, b]]``; without ``x_final`` (an older file), or where
        it is NaN, ``x``'s last sample for the recorded agents, NaN for the others.
    known : ndarray of bool, shape (n,)
    """
    n = ds.sizes["agent"]
    _, _, index = reads.recorded()
    p = np.full((n, 2), np.nan)
    p[index] = ds["x"].isel(time=-1, component=[a, b]).values
    if "x_final" in ds.variables:
        final = ds["x_final"].isel(component=[a, b]).values.astype(float)
        # NaN before any sample was written: x's last sample, where recorded, stands in.
        ok = np.all(np.isfinite(final), axis=1)
        p[ok] = final[ok]
    return p, np.all(np.isfinite(p), axis=1)


def plane_axes(ds, scenario) -> tuple[int, int, str, str]:
    """Which two state components the plane draws, and their axis labels.

    The first two components, as :func:`khop.plotting.animation.position_components`
    takes them: for double integrators (``x = [p, v]``) with positions in
    2-D or more, the first two positions; with 1-D positions, ``(p, v)``: the
    phase plane.

    Raises
    ------
    KhopInputError
        For states of one component: there is no plane to draw.
    """
    dim = ds.sizes["component"]
    if dim < 2:
        raise KhopInputError(
            "the plane figure draws two state components, but this run's states have one"
        )
    positions = dim
    if scenario is not None:
        try:
            from khop.control.team_spec import team_from_spec

            positions = team_from_spec(scenario.agents, ds["agent"].values.tolist()).positions
        except KhopInputError:
            positions = dim  # a file of another version: plain components
    if positions < dim and positions >= 2:
        return 0, 1, "position $p_{i,1}$", "position $p_{i,2}$"
    if positions < dim:
        return 0, 1, "position $p_i$", "velocity $v_i$"
    return 0, 1, "$x_{i,1}$", "$x_{i,2}$"


def target_shape(st: RunStructure, dim: int) -> np.ndarray | None:
    """The formation's offsets ``c``, shape (n, dim), in state coordinates; None if not one.

    For a formation or flock given offsets (rows or a generated shape), as
    the controller builds them (flocking's and a second-order law's are
    positions, padded with zero velocities).
    """
    sc = st.scenario
    if sc is None or st.objective not in ("formation", "flocking"):
        return None
    ctrl = sc.controller
    if ctrl.offsets is None:
        return None
    from khop.network.tasks import offsets_of
    from khop.scenario.schema import OffsetsSpec
    from khop.scenario.team_checks import second_order_law

    width = dim // 2 if second_order_law(ctrl.type, ctrl.gain) else dim
    try:
        if isinstance(ctrl.offsets, OffsetsSpec):
            c = offsets_of(ctrl.offsets, st.n, width)
        else:
            c = np.asarray(ctrl.offsets, dtype=float).reshape(st.n, width)
    except (KhopInputError, ValueError):
        return None
    if width < dim:
        c = np.concatenate([c, np.zeros((st.n, dim - width))], axis=1)
    return c
