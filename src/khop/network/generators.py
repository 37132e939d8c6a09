"""Communication graphs: the :class:`Network`, given by its edges or generated.

``[network] generator = { type = ..., n = ... }`` generates one: each family
builds its edge array directly with numpy (the random geometric graph with a
k-d tree), in time and memory linear in the number of edges, so that a
scenario of 10^5 or 10^6 agents is a few lines of TOML.  Agents are
``0..n-1``.  A generated graph that is not connected is refused, naming the
number of components and the parameter that would connect it (the paper's
Lemma 2 needs a connected graph).  (The :class:`Network` lived in
:mod:`khop.network.graph`, which still exports it.)
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from khop.errors import KhopInputError, KhopWarning
from khop.scenario.schema import COMPONENT_NAMES

__all__ = ["Network", "generate", "generated_network", "unique_pairs"]


@dataclass(frozen=True, slots=True, eq=False)
class Network:
    """An undirected, connected communication graph with labelled agents.

    Agents are indexed ``0..n-1`` in the order their labels were given; every
    array in khop that has an ``agent`` axis uses that order.

    Attributes
    ----------
    labels : tuple of hashable, length n
        Agent labels (ints or strings), in index order.
    edges : ndarray of int, shape (n_edges, 2)
        Each undirected edge once, as index pairs with ``i < j``.
    adjacency : scipy.sparse.csr_array, shape (n, n)
        Symmetric 0/1 adjacency matrix.
    """

    labels: tuple[Hashable, ...]
    edges: np.ndarray
    adjacency: sp.csr_array

    @classmethod
    def from_edges(
        cls,
        edges: Iterable[Sequence[Hashable]],
        nodes: Iterable[Hashable] | None = None,
    ) -> Network:
        """Build a network from an edge list.

        Parameters
        ----------
        edges : iterable of (label, label)
            Undirected edges; duplicates are merged.
        nodes : iterable of label, optional
            Agent order.  By default, labels in order of first appearance in
            ``edges``.

        Raises
        ------
        KhopInputError
            On a self-loop, an edge that is not a pair, a label in ``edges``
            missing from ``nodes``, or a disconnected graph (Lemma 2 needs a
            connected one); the message names the components.
        """
        edge_list = [tuple(e) for e in edges]
        for e in edge_list:
            if len(e) != 2:
                raise KhopInputError(f"edge {list(e)!r} is not a pair of agent labels")
            if e[0] == e[1]:
                raise KhopInputError(
                    f"edge {list(e)!r} is a self-loop; an agent is not its own neighbour"
                )
        if nodes is None:
            labels: list[Hashable] = []
            seen: set[Hashable] = set()
            for e in edge_list:
                for v in e:
                    if v not in seen:
                        seen.add(v)
                        labels.append(v)
        else:
            labels = list(nodes)
            if len(set(labels)) != len(labels):
                raise KhopInputError("agent labels are not unique")
        if len(labels) < 1:
            raise KhopInputError("the network has no agents; give at least one edge")
        if len({str(v) for v in labels}) != len(labels):
            raise KhopInputError(
                "agent labels collide when written as text (e.g. 1 and '1'); use one type"
            )
        index = {v: i for i, v in enumerate(labels)}
        pairs = set()
        for a, b in edge_list:
            for v in (a, b):
                if v not in index:
                    raise KhopInputError(f"edge {[a, b]!r} names unknown agent {v!r}")
            i, j = sorted((index[a], index[b]))
            pairs.add((i, j))
        n = len(labels)
        edge_arr = np.array(sorted(pairs), dtype=np.intp).reshape(-1, 2)
        data = np.ones(2 * len(edge_arr))
        rows = np.concatenate([edge_arr[:, 0], edge_arr[:, 1]])
        cols = np.concatenate([edge_arr[:, 1], edge_arr[:, 0]])
        adjacency = sp.csr_array((data, (rows, cols)), shape=(n, n))
        network = cls(tuple(labels), edge_arr, adjacency)
        network._check_connected()
        return network

    @classmethod
    def from_networkx(cls, graph) -> Network:
        """Build a network from an undirected ``networkx.Graph`` (node order kept)."""
        if graph.is_directed():
            raise KhopInputError("the communication graph must be undirected")
        return cls.from_edges(graph.edges(), nodes=graph.nodes())

    def to_networkx(self):
        """Return the graph as a ``networkx.Graph`` with the agent labels as nodes."""
        import networkx as nx

        graph = nx.Graph()
        graph.add_nodes_from(self.labels)
        graph.add_edges_from((self.labels[i], self.labels[j]) for i, j in self.edges)
        return graph

    @property
    def n(self) -> int:
        """Number of agents."""
        return len(self.labels)

    def index(self, label: Hashable) -> int:
        """Index of the agent with ``label``; a clear error if there is none."""
        try:
            return self.labels.index(label)
        except ValueError:
            raise KhopInputError(
                f"unknown agent {label!r}; agents are {list(self.labels)!r}"
            ) from None

    def neighbors(self, i: int) -> np.ndarray:
        """Indices of the 1-hop neighbours of agent ``i``, ascending."""
        a = self.adjacency
        return np.sort(a.indices[a.indptr[i] : a.indptr[i + 1]])

    def _check_connected(self) -> None:
        count, component = csgraph.connected_components(self.adjacency, directed=False)
        if count > 1:
            groups = [
                [self.labels[i] for i in np.flatnonzero(component == c)] for c in range(count)
            ]
            shown = "; ".join(_short_list(g) for g in groups[:5])
            more = f"; and {count - 5} more" if count > 5 else ""
            raise KhopInputError(
                f"the communication graph is disconnected ({count} components: {shown}{more}); "
                "the k-hop observers need a connected graph (the paper's Lemma 2)"
            )


def _short_list(items: list, limit: int = 8) -> str:
    shown = ", ".join(repr(v) for v in items[:limit])
    return "{" + shown + (f", ... {len(items) - limit} more" if len(items) > limit else "") + "}"


def generated_network(spec) -> Network:
    """The :class:`~khop.network.graph.Network` of a :class:`~khop.scenario.schema.GeneratorSpec`.

    Raises
    ------
    KhopInputError
        For parameters the family does not take or lacks, or a disconnected
        result, with the parameter that would connect it.
    """
    n, edges = generate(spec)
    data = np.ones(2 * len(edges))
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = sp.csr_array((data, (rows, cols)), shape=(n, n))
    count, component = csgraph.connected_components(adjacency, directed=False)
    if count > 1 and spec.component == "largest":
        return _largest_component(spec, edges, adjacency, count, component)
    if count > 1:
        raise KhopInputError(
            f"[network] generator {spec.type!r} with n = {n} gave a disconnected graph "
            f"({count} components); {_connect_hint(spec)}, or keep the largest component "
            "with component = 'largest'"
        )
    return Network(tuple(range(n)), edges, adjacency)


def _largest_component(spec, edges, adjacency, count: int, component: np.ndarray) -> Network:
    """The largest connected component, its agents renumbered ``0..m-1`` in generated order.

    A random geometric graph of fixed mean degree is connected only below a few
    thousand agents (connectivity needs a mean degree near ``ln n``), but
    almost all of it is one giant component: this keeps that component, and
    says how many agents it dropped.
    """
    sizes = np.bincount(component)
    kept = component == int(np.argmax(sizes))
    m = int(kept.sum())
    if m < 2:
        raise KhopInputError(
            f"[network] generator {spec.type!r} with n = {spec.n}: the largest component has "
            f"one agent; {_connect_hint(spec)}"
        )
    new_index = np.cumsum(kept) - 1
    edges = new_index[edges[kept[edges[:, 0]]]]  # both ends share a component
    warnings.warn(
        f"[network] generator {spec.type!r}: kept the largest component, {m:,} of "
        f"{spec.n:,} agents ({spec.n - m:,} dropped in {count - 1:,} other "
        f"component{'s' if count > 2 else ''})",
        KhopWarning,
        stacklevel=3,
    )
    return Network(tuple(range(m)), edges, adjacency[kept][:, kept])


def generate(spec) -> tuple[int, np.ndarray]:
    """``(n, edges)`` for a generator spec.

    Returns
    -------
    n : int
    edges : ndarray of int, shape (m, 2)
        Each undirected edge once, ``i < j``, sorted.
    """
    n, kind = spec.n, spec.type
    _allowed(spec)
    if spec.component not in COMPONENT_NAMES:
        raise KhopInputError(
            f"[network] generator component = {spec.component!r}: one of "
            f"{', '.join(COMPONENT_NAMES)}"
        )
    rng = np.random.default_rng(spec.seed)
    if kind == "path":
        i = np.arange(n - 1)
        edges = np.stack([i, i + 1], axis=1)
    elif kind == "ring":
        if n < 3:
            raise KhopInputError("[network] generator 'ring' needs n >= 3")
        i = np.arange(n)
        edges = np.stack([i, (i + 1) % n], axis=1)
    elif kind == "star":
        edges = np.stack([np.zeros(n - 1, dtype=np.intp), np.arange(1, n)], axis=1)
    elif kind == "grid":
        rows = spec.rows or _near_square(n)
        if n % rows:
            raise KhopInputError(
                f"[network] generator 'grid': n = {n} is not a multiple of rows = {rows}"
            )
        cols = n // rows
        index = np.arange(n).reshape(rows, cols)
        right = np.stack([index[:, :-1].ravel(), index[:, 1:].ravel()], axis=1)
        down = np.stack([index[:-1, :].ravel(), index[1:, :].ravel()], axis=1)
        edges = np.concatenate([right, down])
    elif kind == "erdos_renyi":
        edges = _erdos_renyi(n, _required(spec, "p"), rng)
    elif kind == "small_world":
        edges = _small_world(n, _required(spec, "degree"), spec.p or 0.0, rng)
    else:  # random_geometric
        edges = _random_geometric(n, _radius(spec), rng)
    return n, _canonical(edges)


_PARAMETERS = {
    "path": set(),
    "ring": set(),
    "star": set(),
    "grid": {"rows"},
    "erdos_renyi": {"p"},
    "small_world": {"degree", "p"},
    "random_geometric": {"radius", "mean_degree"},
}


def _allowed(spec) -> None:
    given = {
        k for k in ("radius", "mean_degree", "p", "degree", "rows") if getattr(spec, k) is not None
    }
    extra = given - _PARAMETERS[spec.type]
    if extra:
        takes = ", ".join(sorted(_PARAMETERS[spec.type])) or "none"
        raise KhopInputError(
            f"[network] generator {spec.type!r} does not take {', '.join(sorted(extra))} "
            f"(its parameters: {takes})"
        )
    if spec.type == "random_geometric" and spec.radius is not None and spec.mean_degree is not None:
        raise KhopInputError("[network] generator 'random_geometric': give radius or mean_degree")


def _required(spec, name: str):
    value = getattr(spec, name)
    if value is None:
        raise KhopInputError(f"[network] generator {spec.type!r} needs {name}")
    return value


def _radius(spec) -> float:
    if spec.radius is not None:
        return spec.radius
    if spec.mean_degree is None:
        raise KhopInputError("[network] generator 'random_geometric' needs radius or mean_degree")
    # n pi r^2 agents fall within r of an agent in the unit square (edges aside).
    return math.sqrt(spec.mean_degree / (math.pi * spec.n))


def _near_square(n: int) -> int:
    rows = int(math.isqrt(n))
    while n % rows:
        rows -= 1
    return rows


def unique_pairs(first: np.ndarray, second: np.ndarray, n: int) -> np.ndarray:
    """``np.unique(np.sort(np.stack([first, second], axis=1), axis=1), axis=0)``, faster.

    Each pair of agents ``0..n-1`` as one integer ``min n + max``: one sort of
    integers, not of rows, and the same rows in the same (lexicographic) order.

    Returns
    -------
    ndarray of first's dtype, shape (m, 2)
    """
    if n >= 2**31:  # min n + max would leave 64 bits
        return np.unique(np.sort(np.stack([first, second], axis=1), axis=1), axis=0)
    low, high = np.minimum(first, second), np.maximum(first, second)
    key = np.sort(low.astype(np.int64) * n + high)
    first_of_run = np.ones(len(key), dtype=bool)  # np.unique's, without its hashing
    first_of_run[1:] = key[1:] != key[:-1]
    key = key[first_of_run]
    return np.stack([key // n, key % n], axis=1).astype(np.result_type(first, second))


def _canonical(edges: np.ndarray) -> np.ndarray:
    edges = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    edges = edges[edges[:, 0] != edges[:, 1]]
    return unique_pairs(edges[:, 0], edges[:, 1], int(edges.max(initial=0)) + 1)


def _random_geometric(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial import cKDTree

    points = rng.uniform(size=(n, 2))
    return cKDTree(points).query_pairs(radius, output_type="ndarray")


def _erdos_renyi(n: int, p: float, rng: np.random.Generator) -> np.ndarray:
    """G(n, p): the number of edges drawn first, then that many distinct pairs.

    Memory follows the edges, not the ``n (n - 1) / 2`` pairs.
    """
    m = int(rng.binomial(n * (n - 1) // 2, p))
    edges = np.empty((0, 2), dtype=np.intp)
    while len(edges) < m:
        draw = rng.integers(0, n, size=(2 * (m - len(edges)) + 8, 2))
        edges = _canonical(np.concatenate([edges, draw]))
    # Distinct pairs drawn uniformly, then m of them at random: uniform over m-sets.
    return edges[rng.permutation(len(edges))[:m]]


def _small_world(n: int, degree: int, p: float, rng: np.random.Generator) -> np.ndarray:
    if degree % 2 or degree >= n:
        raise KhopInputError(
            f"[network] generator 'small_world': degree = {degree} must be even and below n = {n}"
        )
    i = np.arange(n)
    lattice = np.concatenate(
        [np.stack([i, (i + s) % n], axis=1) for s in range(1, degree // 2 + 1)]
    )
    # Watts-Strogatz: each lattice edge's far end moves, with probability p, to a random agent.
    move = rng.uniform(size=len(lattice)) < p
    lattice[move, 1] = rng.integers(0, n, size=int(move.sum()))
    return lattice


def _connect_hint(spec) -> str:
    n = spec.n
    if spec.type == "random_geometric":
        # Connected with high probability above r = sqrt(log n / (pi n)) (Penrose).
        r = math.sqrt(math.log(n) / (math.pi * n))
        return (
            f"raise radius to about {1.5 * r:.3g} (mean_degree about "
            f"{math.pi * n * (1.5 * r) ** 2:.3g}), or change seed"
        )
    if spec.type == "erdos_renyi":
        return f"raise p above about {1.5 * math.log(n) / n:.3g} (log(n) / n), or change seed"
    if spec.type == "small_world":
        return "lower p, or raise degree, or change seed"
    return "a bug: this family is always connected; please report it"
