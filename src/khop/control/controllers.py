"""Team controllers on a task graph, fed by true neighbour states and k-hop estimates.

Agent ``i``'s controller sees the true states of its 1-hop neighbours and its
own estimates ``xhat^i_j`` of the agents 2..k hops away.  For a task edge
``(i, j)`` it uses ``y_ij = x_j`` when ``j`` is a communication neighbour and
``y_ij = xhat^i_j`` otherwise (the paper's equation (56)).  A task edge to an
agent farther than k hops cannot be served and is refused at set-up.

Every controller here is one linear law

    u_i = K sum_{j in N^T_i} ((y_ij - c_j) - (x_i - c_i)) - K_d x_i,

with offsets ``c`` (zero for consensus), a feedback matrix ``K`` (``gain I``
for consensus and formation, ``[[0, 0], [k_p I, k_v I]]`` for flocking) and a
damping matrix ``K_d`` (flocking only).  The sum is taken as written, one
difference ``(y_ij - x_i)`` per task edge in a fixed order
(:mod:`khop.control.task_terms`), plus ``L_T c`` summed in the same order:
at agreement ``u`` is exactly ``+0.0``, and the per-agent law
(:func:`agent_input`) gives the same floats as the vectorised one.  ``K`` and
``K_d`` act row by row in a fixed order, not through BLAS, for the same reason.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from khop.control.input_gains import TeamGains, group_matrices, realised_gains
from khop.control.objectives import flocking_error, objective_error
from khop.control.task_edges import task_edge_indices, warn_if_disconnected, within_k
from khop.control.task_terms import FeedbackGains, TermSum, central_parts
from khop.errors import KhopInputError, closest
from khop.network.graph import PairStructure
from khop.network.pairs import entries
from khop.scenario.team_checks import second_order_law

__all__ = [
    "CONTROLLERS",
    "FLOCKING_GAINS",
    "TaskController",
    "flocking_gains",
    "make_controller",
]

CONTROLLERS = {
    "consensus": "u_i = sum over task neighbours j of (y_ij - x_i)",
    "formation": "u_i = sum over task neighbours j of ((y_ij - c_j) - (x_i - c_i)), offsets c; "
    "with gain = {position, velocity, damping}, double integrators' second-order law",
    "flocking": "double integrators x = [p, v]: a_i = sum over task neighbours j of "
    "(-k_p ((p_i - p_j) - (c_i - c_j)) - k_v (v_i - v_j)) - k_d v_i",
    "linear": "u_i = K_i sum over task neighbours j of ((y_ij - c_j) - (x_i - c_i)) - D_i x_i, "
    "K_i and D_i (m x N) per group, offsets c optional",
}

#: Keys of a flocking ``gain`` table and their defaults: ``k_p``, ``k_v``, ``k_d``.
FLOCKING_GAINS = {"position": 1.0, "velocity": 1.0, "damping": 0.0}


@dataclass(frozen=True, slots=True, eq=False)
class TaskController:
    """A linear task-graph controller ``u = (sum_j (y_ij - x_i) + (L_T c)_i) K^T - x_i K_d^T``.

    The sum runs over agent ``i``'s task partners, its 1-hop ones (true
    ``x_j``, as ``true_part`` stores them) first, then those served by its
    estimates (as ``estimate_part`` stores them), each difference added in
    turn to a running sum started at ``+0.0``; the centralised law takes the
    same partners in the same order on true states, so with exact estimates
    the two laws give the same floats.

    Consensus (``kind = "consensus"``): under perfect knowledge ``u = -L_T x``,
    and with estimates ``u = -L_T x - v``, ``v_i = sum_{j in N^T_i \\ N_i}
    x~^i_j``.  The paper's (57) shows ``||x||_A <= e^{-lambda_2 t}
    ||x(0)||_A + sup ||v|| / lambda_2`` (``A`` the consensus set): set-ISS
    with respect to the estimation error, so Theorem 3 gives consensus once
    the observers converge.  With a drift ``f`` of Lipschitz constant
    ``l_f`` (the same ``f`` for every agent), the disagreement ``z = x -
    1 mean(x)`` obeys ``z' = Pi (F(x) - F(1 mean(x))) - L_T z - Pi v``
    (``Pi`` the projection off ``1``), so ``d/dt ||z|| <= -(lambda_2 -
    l_f) ||z|| + ||v||``: set-ISS again when ``lambda_2(L_T) > l_f`` (with
    ``gain``, ``gain lambda_2 > l_f``).

    Formation (``kind = "formation"``): the same argument applied to
    ``z_i = x_i - c_i``, which obeys the consensus dynamics; the set is
    ``{x : x_i - c_i = x_j - c_j}``.

    Flocking (``kind = "flocking"``, double integrators ``x_i = [p_i, v_i]``,
    ``A = [[0, I], [0, 0]]``): the input acts on the velocities only, ``u_i =
    [0, a_i]`` with ``a_i = sum_j (-k_p ((p_i - p_j) - (c_i - c_j)) - k_v (v_i
    - v_j)) - k_d v_i``.  With ``z = p - c`` and perfect knowledge the stacked
    loop is linear, ``[z; v]' = ([[0, I], [-k_p L_T, -k_v L_T - k_d I]] ⊗ I)
    [z; v]``.  On each eigenvector of ``L_T`` with eigenvalue ``lambda > 0``
    it is ``s^2 + (k_v lambda + k_d) s + k_p lambda``, Hurwitz for ``k_p, k_v
    > 0, k_d >= 0``; a connected task graph has ``lambda > 0`` on the whole
    disagreement subspace (``1_n``'s complement), so the loop decays
    exponentially, at the slowest of those roots' rates ``alpha``, to the set
    ``A = {x : z_i = z_j, v_i = v_j}`` (the offsets' shape, translating at a
    common velocity).  With estimates, ``a_i`` gains the additive term ``w_i
    = -sum_{j in N^T_i \\ N_i} (k_p p~^i_j + k_v v~^i_j)``, so by variation
    of constants ``||x(t)||_A <= c e^{-alpha t} ||x(0)||_A + (c / alpha) sup
    ||w||`` for a constant ``c`` of the modal transformation: set-ISS with
    respect to the estimation error, and Theorem 3 gives the flock once the
    observers converge.

    Attributes
    ----------
    kind : str
    task_edges : ndarray of int, shape (m, 2)
        Undirected task edges as agent indices, ``i < j``.
    feedback : ndarray, shape (N, N), or None
        ``K``, the law in state-derivative coordinates (None for ``kind =
        "linear"``, whose gains are given per agent).
    damping : ndarray, shape (N, N), or None
        ``K_d`` (zero except for a damped flock or second-order formation).
    true_part : scipy.sparse.csr_array, shape (n, n)
        ``C_true[i, j] = 1`` for task edges served by the true ``x_j``.
    estimate_part : scipy.sparse.csr_array, shape (n, n_pairs)
        ``C_est[i, p] = 1`` for task edges served by the estimate of pair ``p = (i, j)``.
    adjacency : scipy.sparse.csr_array, shape (n, n)
        The task graph's adjacency ``C_true + C_est`` seen on true states.
    degree : ndarray, shape (n, 1)
        Task degrees.
    bias : ndarray, shape (n, N)
        ``L_T c``, row ``i`` summed as ``0 - sum_j (c_j - c_i)`` in the law's
        partner order (zero for consensus): at a formation where every
        ``fl(x_j - x_i)`` is ``fl(c_j - c_i)`` the law's sum cancels it exactly.
    offsets : ndarray, shape (n, N)
        Offsets ``c`` in state coordinates (zero for consensus; for flocking
        the position offsets, with zero velocity offsets).
    input_gains : TeamGains, optional
        Each agent's ``K_i, D_i`` (``m x N``), the law through its own ``B_i``
        (:mod:`khop.control.input_gains`); None: ``K`` and ``K_d`` for every agent.
    second_order : bool
        The law is flocking's second-order one on ``x = [p, v]`` (flocking, or a
        formation with a gain table).
    """

    kind: str
    task_edges: np.ndarray
    feedback: np.ndarray
    damping: np.ndarray
    true_part: sp.csr_array
    estimate_part: sp.csr_array
    adjacency: sp.csr_array
    degree: np.ndarray
    bias: np.ndarray
    offsets: np.ndarray
    input_gains: TeamGains | None = None
    second_order: bool = False
    _gains: TeamGains = field(init=False, repr=False)
    _biased: bool = field(init=False, repr=False)
    # The sums' layouts: observer-fed (true_part, estimate_part), centralised.
    _law: TermSum = field(init=False, repr=False)
    _central: TermSum = field(init=False, repr=False)

    def __post_init__(self):
        gains = self.input_gains
        if gains is None:  # the paper's B = I: one K for every agent
            n = self.true_part.shape[0]
            gains = TeamGains((FeedbackGains(self.feedback, self.damping),), np.zeros(n, int))
        object.__setattr__(self, "_gains", gains)
        object.__setattr__(self, "_biased", bool(np.any(self.bias)))
        true_part, estimate_part = sp.csr_array(self.true_part), sp.csr_array(self.estimate_part)
        object.__setattr__(self, "_law", TermSum.of((true_part, estimate_part)))
        central = TermSum.of(central_parts(true_part, self.adjacency))
        object.__setattr__(self, "_central", central)

    def input(self, x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """Control inputs of all agents.

        Parameters
        ----------
        x : ndarray, shape (n, N)
        xhat : ndarray, shape (n_pairs, N)

        Returns
        -------
        ndarray, shape (n, m)
        """
        return self._input(self._law(x, (x, xhat)), x)

    def input_received(self, neighbours: np.ndarray, x: np.ndarray, xhat: np.ndarray):
        """Control inputs with the 1-hop terms as received, shape (n, m).

        ``neighbours``, shape (nnz(true_part), N): what each agent holds of
        each 1-hop task partner's state, one row per entry of ``true_part``
        in its storage order (``x[true_part.indices]`` for a perfect
        channel; older or lost values through a modelled one,
        :mod:`khop.stepping.perturbed`).
        """
        terms = self._law.sizes[0]
        if neighbours.shape[0] != terms:  # (n, N) sums are the old contract, refused loudly
            raise ValueError(f"neighbours: {neighbours.shape[0]} rows, not one per term ({terms})")
        return self._input(self._law(x, (neighbours, xhat), by_entry=(True, False)), x)

    def centralised_input(self, x: np.ndarray) -> np.ndarray:
        """The same law with true states everywhere (the reference controller), shape (n, m)."""
        return self._input(self._central(x, (x, x)), x)

    def _input(self, summed: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``(summed + L_T c) K^T - x K_d^T``; ``summed`` is fresh, so it is reused."""
        if self._biased:
            summed += self.bias
        return self._gains(summed, x)

    @property
    def gains(self) -> TeamGains:
        """Every agent's ``K_i`` and ``D_i``, applied row by row (``gains.of(i)`` is what
        :func:`agent_input` takes)."""
        return self._gains

    @property
    def input_dim(self) -> int:
        """``m``, the width of every agent's input."""
        return self._gains.input_dim

    def objective_error(self, x: np.ndarray) -> np.ndarray:
        """The objective error (docs/design-notes.md), shape ``(...,)`` for ``x`` of shape
        ``(..., n, N)``.

        Consensus and formation: :func:`objective_error` (after the offsets);
        flocking: :func:`flocking_error`.
        """
        if self.kind == "flocking":
            half = self.offsets.shape[-1] // 2
            return flocking_error(x, self.offsets[:, :half])
        return objective_error(x, None if self.kind == "consensus" else self.offsets)


def flocking_gains(gain) -> tuple[float, float, float]:
    """``(k_p, k_v, k_d)`` from a flocking ``gain``: a number (``k_p = k_v``, ``k_d = 0``)
    or a mapping with keys of :data:`FLOCKING_GAINS`.

    Raises
    ------
    KhopInputError
        For an unknown key, a non-positive ``k_p`` or ``k_v`` or a negative ``k_d``.
    """
    if not isinstance(gain, Mapping):
        k = _gain_value("[controller] gain", gain, positive=True)
        return k, k, 0.0
    for key in gain:
        if key not in FLOCKING_GAINS:
            raise KhopInputError(
                f"unknown key [controller] gain.{key}{closest(str(key), FLOCKING_GAINS)}; "
                f"valid keys: {', '.join(FLOCKING_GAINS)}"
            )
    values = {**FLOCKING_GAINS, **gain}
    return (
        _gain_value("[controller] gain.position", values["position"], positive=True),
        _gain_value("[controller] gain.velocity", values["velocity"], positive=True),
        _gain_value("[controller] gain.damping", values["damping"], positive=False),
    )


def _gain_value(where: str, value, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
        raise KhopInputError(f"{where} = {value!r} is not a number")
    v = float(value)
    if not np.isfinite(v) or v < 0 or (positive and v == 0):
        raise KhopInputError(
            f"{where} = {value!r} is not a {'positive' if positive else 'non-negative'} number"
        )
    return v


def make_controller(
    structure: PairStructure,
    kind: str,
    task_edges: Iterable[Sequence[Hashable]],
    dim: int,
    *,
    offsets=None,
    gain=1.0,
    task_index: np.ndarray | None = None,
    team=None,
    feedback=None,
    damping=None,
) -> TaskController:
    """Build a task-graph controller served by the observer of ``structure``.

    Parameters
    ----------
    structure : PairStructure
    kind : {"consensus", "formation", "flocking"}
    task_edges : iterable of (label, label), or None
        Pairs of labels (None when ``task_index`` is given).
    dim : int
        State dimension ``N`` (even for flocking: positions, then velocities).
    offsets : array_like, optional
        Formation offsets ``c_i``, shape (n, N), one row per agent in label
        order (required); flocking position offsets, shape (n, N / 2)
        (default zero).
    gain : float or mapping
        ``k`` of ``K = k I``.  For flocking a number sets ``k_p = k_v``, or a
        mapping ``{"position": k_p, "velocity": k_v, "damping": k_d}`` (keys
        optional, defaults :data:`FLOCKING_GAINS`).

    task_index : ndarray of int, shape (m, 2), optional
        The task edges as agent index pairs instead of labels (what
        :func:`khop.network.tasks.task_edges_of` generates): no lookup per edge.
    team : khop.control.team.Team, optional
        The agents' models: with input matrices each agent applies the law
        through its own ``B_i`` (:func:`~khop.control.input_gains.realised_gains`).
    feedback, damping : array_like of shape (m, N), or mapping of group name to one
        ``K_i`` and ``D_i`` of ``kind = "linear"`` (``damping`` optional, zero).

    Raises
    ------
    KhopInputError
        For an unknown kind or label, a self-loop, bad offsets or gains, or a
        task edge whose endpoints are farther apart than ``k`` hops (naming
        the edge and its distance).
    """
    if kind not in CONTROLLERS:
        raise KhopInputError(
            f"unknown controller type {kind!r}{closest(kind, CONTROLLERS)}; "
            f"valid: {', '.join(CONTROLLERS)}"
        )
    network = structure.network
    n = network.n
    second_order = second_order_law(kind, gain)
    if second_order and team is not None:
        _require_second_order(kind, team)
    input_gains = None
    if kind == "linear":
        input_gains = _linear_gains(team, dim, n, feedback, damping)
        feedback = damping = None
    elif second_order:
        if dim % 2:
            raise KhopInputError(
                f"a {kind} controller with gains {{position, velocity}} needs an even state "
                f"dimension (positions, then velocities), got dim = {dim}"
            )
        k_p, k_v, k_d = flocking_gains(gain)
        half = dim // 2
        feedback = np.zeros((dim, dim))
        feedback[half:, :half] = k_p * np.eye(half)
        feedback[half:, half:] = k_v * np.eye(half)
        damping = np.zeros((dim, dim))
        damping[half:, half:] = k_d * np.eye(half)
    else:
        if isinstance(gain, Mapping):
            raise KhopInputError(
                f"[controller] gain is a table; a table of gains is for flocking or a "
                f"formation, {kind} takes one positive number"
            )
        feedback = _gain_value("[controller] gain", gain, positive=True) * np.eye(dim)
        damping = np.zeros((dim, dim))
    if team is not None and team.has_input_matrix and input_gains is None:
        input_gains = realised_gains(team, feedback, damping)
    if task_index is not None:
        ends = np.asarray(task_index, dtype=np.intp).reshape(-1, 2)
        if np.any((ends < 0) | (ends >= n)) or np.any(ends[:, 0] == ends[:, 1]):
            raise KhopInputError("task edge index pairs must name two different agents 0..n-1")
        edges = within_k(structure, ends)
    else:
        edges = task_edge_indices(structure, task_edges)
    directed = np.r_[edges, edges[:, ::-1]]
    rows, cols = directed[:, 0], directed[:, 1]
    adjacent = np.tile(entries(structure.hops, edges[:, 0], edges[:, 1]) == 1, 2)  # d symmetric
    true_part = sp.csr_array(
        (np.ones(adjacent.sum()), (rows[adjacent], cols[adjacent])), shape=(n, n)
    )
    far = ~adjacent
    pair_idx = entries(structure.pair_of, rows[far], cols[far]).astype(np.intp) - 1
    if np.any(pair_idx < 0):  # cannot happen for distance 2..k, kept as a guard
        raise KhopInputError("a task edge has no estimate to serve it")
    estimate_part = sp.csr_array(
        (np.ones(far.sum()), (rows[far], pair_idx)), shape=(n, structure.n_pairs)
    )
    degree = np.bincount(rows, minlength=n).astype(float)[:, None]
    warn_if_disconnected(structure, edges)
    c = _offsets(kind, offsets, n, dim, second_order)
    adjacency = sp.csr_array((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    # L_T c as 0 - sum_j (c_j - c_i) in the laws' partner order: at a formation
    # the law's sum of fl(x_j - x_i) = fl(c_j - c_i) cancels it exactly.
    central = TermSum.of(central_parts(true_part, adjacency))
    bias = np.subtract(0.0, central(c, (c, c)))
    return TaskController(
        kind=kind,
        task_edges=edges,
        feedback=feedback,
        damping=damping,
        true_part=true_part,
        estimate_part=estimate_part,
        adjacency=adjacency,
        degree=degree,
        bias=bias,
        offsets=c,
        input_gains=input_gains,
        second_order=second_order,
    )


def _require_second_order(kind: str, team) -> None:
    """The second-order law reads ``x = [p, v]`` with ``p' = v``: every model must be so."""
    for name, model in zip(team.names, team.models, strict=True):
        if not model.second_order:
            whose = "the agents'" if team.is_homogeneous else f"group {name!r}'s"
            law = "flocking" if kind == "flocking" else "a formation with a gain table"
            raise KhopInputError(
                f"[controller] {law} runs the second-order law on x = [p, v] with p' = v "
                f"(double integrators), but {whose} model {model.name} (N = {model.dim}) is "
                "not one; give gain one number for the first-order law"
            )


def _linear_gains(team, dim: int, n: int, feedback, damping) -> TeamGains:
    """``K_i, D_i`` of ``type = "linear"``, per group of ``team`` (one group without one)."""
    if team is None:
        from khop.control.dynamics import make_model  # a team of one model, B = I
        from khop.control.team import Team

        team = Team.homogeneous(make_model("single_integrator", dim), n)
    shape = (team.input_dim, dim)
    Ks = group_matrices("feedback", feedback, team, shape, required=True)
    Ds = group_matrices("damping", damping, team, shape, required=False)
    return TeamGains(
        tuple(FeedbackGains(K, D) for K, D in zip(Ks, Ds, strict=True)), team.group
    )


def _offsets(kind: str, offsets, n: int, dim: int, second_order: bool) -> np.ndarray:
    """Offsets in state coordinates, shape (n, dim): zero, as given, or positions padded."""
    if kind == "consensus":
        if offsets is not None:
            raise KhopInputError(
                "[controller] offsets is set for consensus; offsets are for a formation or flocking"
            )
        return np.zeros((n, dim))
    if kind in ("flocking", "linear") and offsets is None:
        return np.zeros((n, dim))
    if offsets is None:
        raise KhopInputError("[controller] offsets is required for a formation")
    c = np.asarray(offsets, dtype=float)
    width = dim // 2 if second_order else dim
    what = "position offset" if second_order else "offset"
    if c.shape != (n, width):
        raise KhopInputError(
            f"[controller] offsets has shape {c.shape}, expected ({n}, {width}): one {what} row "
            "per agent"
        )
    if not np.all(np.isfinite(c)):
        raise KhopInputError("[controller] offsets contains NaN or infinity")
    if second_order:  # positions only: a velocity offset has no steady flock
        c = np.concatenate([c, np.zeros((n, dim - width))], axis=1)
    return c
