"""A literal transcription of the paper's k-hop observers with the P-hat selection matrices.

Zaccherini, Liu, Dimarogonas, "Communication-aware Multi-agent Systems Control
Based on k-hop Distributed Observers" (ECC 2025), ``paper/khop-observers-paper.tex``.
Equation numbers are those of that source, counting its numbered displays in
order (every ``equation`` environment is numbered); the LaTeX label is given
too, since other texts number them differently (the project brief calls the
state observer "(9)" and the input observer "(27)"):

* (1)  ``x_i' = f(x_i) + A x_i + u_i`` (``eq: agent's dynamic``).
* (2)  ``x = [x_1^T, ..., x_n^T]^T`` (``eq:vector of state``).
* (4)  ``xhat^i = [(xhat^i_{n_1^i})^T, ..., (xhat^i_{n_eta_i^i})^T]^T``
  (``definition of input and state estimations done by agent i``).
* (9)  ``bold Phat_i = Phat_i ⊗ I_N``, ``Phat_i = [e_{n_1^i} ... e_{n_eta_i^i}]^T``
  (``eq: definition of the matrix P``, Section II "Communication Graph");
  ``P_i`` selects the 1-hop neighbours of ``i`` the same way.
* (12) the state observer and its innovation ``xi^i``
  (``Eq: State observer dynamic``).
* (13) ``f(xhat^i)`` blockwise (``f estimate definition``).
* (14) ``A^i = I ⊗ A``, ``Omega^i = Omega^i ⊗ I_N``, ``Theta^i = Theta^i ⊗ I_N``,
  ``G^i = I ⊗ G`` (``Eq: matrix A definition``).
* (15) ``Omega^i = diag(omega_{n_1^i}, ...)``, ``Theta^i = diag(theta_{n_1^i}, ...)``
  (``Omega and theta definition``).
* (44) the input observer ``uhat^i' = Pi^i sign(rho^i)``, ``rho^i`` as ``xi^i``
  with ``u``, ``uhat`` in place of ``x``, ``xhat``, ``Pi^i = diag(pi_{n_1^i}, ...) ⊗ I_N``
  (``Eq: Input observer dynamic``).

This module is a test oracle: it is written from the paper alone and does not
import ``khop``.  Indices are 0-based (the paper's agent ``1`` is index ``0``).
Every selection matrix is dense and built once; every product of equation (12)
is evaluated right to left as a chain of matrix-vector products, exactly in
the order the paper writes it.  It is deliberately slow.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["LiteralObserver", "hop_distances_bfs", "sign"]


def sign(v: np.ndarray) -> np.ndarray:
    """The paper's sign (Section II, Notation): ``+1`` if ``v >= 0``, ``-1`` if ``v < 0``.

    Parameters
    ----------
    v : ndarray, any shape

    Returns
    -------
    ndarray of float, same shape as ``v``
    """
    return np.where(np.asarray(v) >= 0, 1.0, -1.0)


def hop_distances_bfs(adjacency: np.ndarray) -> np.ndarray:
    """Shortest-path hop distances by breadth-first search from every agent.

    Parameters
    ----------
    adjacency : ndarray, shape (n, n)
        Symmetric 0/1 adjacency matrix.

    Returns
    -------
    ndarray of int, shape (n, n)
        ``d[i, j]`` = number of edges on a shortest path from ``i`` to ``j``;
        ``-1`` where ``j`` cannot be reached from ``i``.
    """
    n = adjacency.shape[0]
    neighbours = [np.flatnonzero(adjacency[i]) for i in range(n)]
    dist = np.full((n, n), -1, dtype=int)
    for s in range(n):
        dist[s, s] = 0
        queue = deque([s])
        while queue:
            a = queue.popleft()
            for b in neighbours[a]:
                if dist[s, b] < 0:
                    dist[s, b] = dist[s, a] + 1
                    queue.append(b)
    return dist


class LiteralObserver:
    """The paper's k-hop state and input observers, transcribed literally.

    Parameters
    ----------
    adjacency : ndarray, shape (n, n)
        Symmetric 0/1 adjacency matrix of the undirected communication graph
        (Section II), zero diagonal.
    k : int
        Hop radius, ``k >= 2``.
    dim : int
        State dimension ``N`` of each agent.

    Attributes
    ----------
    n, k, dim : int
    distances : ndarray of int, shape (n, n)
        BFS hop distances.
    neighbours : list of ndarray of int, length n
        ``N_i``: the 1-hop neighbours of ``i`` (distance 1), ascending.
    khop : list of ndarray of int, length n
        ``N_i^{k-hop} = {n_1^i, ..., n_eta_i^i}``: agents at hop distance
        ``2..k`` from ``i``, ascending (Section II; "a p-hop path from j to i
        with 2 <= p <= k", read as shortest-path distance, as Example 1 does).
    eta : ndarray of int, shape (n,)
        ``eta_i = |N_i^{k-hop}|``.
    Phat_small : list of ndarray, ``Phat_small[i]`` of shape (eta_i, n)
        ``Phat_i = [e_{n_1^i} ... e_{n_eta_i^i}]^T`` (Section II, in eq. (9)).
    Phat : list of ndarray, ``Phat[i]`` of shape (eta_i * N, n * N)
        ``bold Phat_i = Phat_i ⊗ I_N`` (eq. (9)); ``x^i = bold Phat_i x``.
    P_small : list of ndarray, ``P_small[i]`` of shape (|N_i|, n)
        The ``|N_i| x n`` matrix selecting the 1-hop neighbours of ``i``
        (Section II, after eq. (9); Example 1: ``P_1 = [0 1 0 0]``).
    P : list of ndarray, ``P[i]`` of shape (|N_i| * N, n * N)
        ``bold P_i = P_i ⊗ I_N``.
    """

    def __init__(self, adjacency: np.ndarray, k: int, dim: int) -> None:
        adj = np.asarray(adjacency)
        if adj.ndim != 2 or adj.shape[0] != adj.shape[1]:
            raise ValueError(f"adjacency must be square, got shape {adj.shape}")
        if not np.array_equal(adj, adj.T):
            raise ValueError("adjacency must be symmetric (undirected graph)")
        if not np.all((adj == 0) | (adj == 1)) or np.any(np.diag(adj)):
            raise ValueError("adjacency must be 0/1 with a zero diagonal")
        if int(k) != k or k < 2:
            raise ValueError(f"k must be an integer >= 2, got {k!r}")
        if int(dim) != dim or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        self.n = n = adj.shape[0]
        self.k = int(k)
        self.dim = N = int(dim)
        self.distances = hop_distances_bfs(adj)
        if np.any(self.distances < 0):
            raise ValueError("the communication graph must be connected")

        # Section II: N_i (1-hop) and N_i^{k-hop} = {n_1^i, ..., n_eta_i^i}, ascending.
        self.neighbours = [np.flatnonzero(self.distances[i] == 1) for i in range(n)]
        self.khop = [
            np.flatnonzero((self.distances[i] >= 2) & (self.distances[i] <= self.k))
            for i in range(n)
        ]
        self.eta = np.array([len(s) for s in self.khop], dtype=int)

        e = np.eye(n)  # row j of e is e_j^T
        I_N = np.eye(N)
        # Phat_i = [e_{n_1^i} e_{n_2^i} ... e_{n_eta_i^i}]^T, shape (eta_i, n).
        self.Phat_small = [e[s].reshape(len(s), n) for s in self.khop]
        # Eq. (8): bold Phat_i = Phat_i ⊗ I_N, shape (eta_i N, n N).
        self.Phat = [np.kron(p, I_N) for p in self.Phat_small]
        # P_i: the |N_i| x n matrix selecting the 1-hop neighbours of i; bold P_i = P_i ⊗ I_N.
        self.P_small = [e[s].reshape(len(s), n) for s in self.neighbours]
        self.P = [np.kron(p, I_N) for p in self.P_small]

        self._cache_key: tuple | None = None
        self._cache: dict[str, list[np.ndarray]] = {}

    # ------------------------------------------------------------------ eq. (12)
    def xi(self, x: np.ndarray, xhat: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The innovation ``xi^i`` of eq. (12) for every agent (``rho^i`` of eq. (44) too).

        Transcribes, for each ``i``::

            xi^i = sum_{j in N_i} [ Phat_i( -Phat_j^T Phat_j Phat_i^T xhat^i
                                             + Phat_i^T Phat_i Phat_j^T xhat^j )
                                  + Phat_i( -P_j^T P_j Phat_i^T xhat^i
                                             + Phat_i^T Phat_i P_j^T P_j x ) ]

        (bold matrices, eq. (9)), each product evaluated right to left as
        matrix-vector products.  With ``u`` and ``uhat`` in place of ``x`` and
        ``xhat`` this is ``rho^i`` of eq. (44).

        Parameters
        ----------
        x : ndarray, shape (n * N,)
            Stacked true states ``x = [x_1^T, ..., x_n^T]^T`` (eq. (2)).
        xhat : sequence of n ndarrays, ``xhat[i]`` of shape (eta_i * N,)
            ``xhat^i = [(xhat^i_{n_1^i})^T, ..., (xhat^i_{n_eta_i^i})^T]^T`` (eq. (4)).

        Returns
        -------
        list of n ndarrays, ``xi[i]`` of shape (eta_i * N,)
        """
        x = self._check_global(x)
        xhat = self._check_local(xhat)
        out = []
        for i in range(self.n):
            Ph_i = self.Phat[i]
            xh_i = xhat[i]
            xi_i = np.zeros(Ph_i.shape[0])
            for j in self.neighbours[i]:  # eq. (12): sum over j in N_i
                Ph_j = self.Phat[j]
                P_j = self.P[j]
                # Phat_i( -Phat_j^T Phat_j Phat_i^T xhat^i + Phat_i^T Phat_i Phat_j^T xhat^j )
                est = -(Ph_j.T @ (Ph_j @ (Ph_i.T @ xh_i))) + Ph_i.T @ (Ph_i @ (Ph_j.T @ xhat[j]))
                xi_i += Ph_i @ est
                # Phat_i( -P_j^T P_j Phat_i^T xhat^i + Phat_i^T Phat_i P_j^T P_j x )
                rel = -(P_j.T @ (P_j @ (Ph_i.T @ xh_i))) + Ph_i.T @ (Ph_i @ (P_j.T @ (P_j @ x)))
                xi_i += Ph_i @ rel
            out.append(xi_i)
        return out

    # ------------------------------------------------------- eqs. (14), (15)
    def _block_matrices(
        self,
        omega: np.ndarray,
        theta: np.ndarray,
        pi: np.ndarray,
        G: np.ndarray,
        A: np.ndarray | None,
    ) -> dict[str, list[np.ndarray]]:
        """The per-agent block matrices of eqs. (14), (15) and (44), built once per gain set.

        Returns
        -------
        dict of lists of n ndarrays, each ``(eta_i N, eta_i N)``:
            ``"A"``: ``A^i = I_{eta_i} ⊗ A`` (absent when ``A`` is None),
            ``"Omega"``: ``Omega^i ⊗ I_N``, ``Omega^i = diag(omega_{n_1^i}, ...)``,
            ``"Theta"``: ``Theta^i ⊗ I_N``, ``Theta^i = diag(theta_{n_1^i}, ...)``,
            ``"Pi"``: ``Pi^i ⊗ I_N``, ``Pi^i = diag(pi_{n_1^i}, ...)`` (eq. (44)),
            ``"G"``: ``G^i = I_{eta_i} ⊗ G``.
        """
        key = tuple(None if a is None else (a.shape, a.tobytes()) for a in (omega, theta, pi, G, A))
        if key == self._cache_key:
            return self._cache
        I_N = np.eye(self.dim)
        mats: dict[str, list[np.ndarray]] = {"Omega": [], "Theta": [], "Pi": [], "G": []}
        if A is not None:
            mats["A"] = []
        for i in range(self.n):
            s = self.khop[i]  # gains indexed by the ESTIMATED agent n_p^i
            I_eta = np.eye(len(s))
            if A is not None:
                mats["A"].append(np.kron(I_eta, A))  # eq. (14): A^i = I_{eta_i} ⊗ A
            mats["Omega"].append(np.kron(np.diag(omega[s]), I_N))  # eqs. (14), (15)
            mats["Theta"].append(np.kron(np.diag(theta[s]), I_N))  # eqs. (14), (15)
            mats["Pi"].append(np.kron(np.diag(pi[s]), I_N))  # eq. (44): Pi^i ⊗ I_N
            mats["G"].append(np.kron(I_eta, G))  # eq. (14): G^i = I_{eta_i} ⊗ G
        self._cache_key = key
        self._cache = mats
        return mats

    # -------------------------------------------------------- eqs. (12), (44)
    def rates(
        self,
        x: np.ndarray,
        u: np.ndarray,
        xhat: Sequence[np.ndarray],
        uhat: Sequence[np.ndarray],
        omega: np.ndarray,
        theta: np.ndarray,
        pi: np.ndarray,
        G: np.ndarray,
        A: np.ndarray | None = None,
        f: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Right-hand sides of the state observer (12) and the input observer (44).

        For each agent ``i``::

            xhat^i' = f(xhat^i) + A^i xhat^i + Omega^i G^i xi^i
                      + Theta^i sign(G^i xi^i) + uhat^i          (eq. (12))
            uhat^i' = Pi^i sign(rho^i)                           (eq. (44))

        Parameters
        ----------
        x, u : ndarray, shape (n * N,)
            Stacked true states and inputs (eq. (2)).
        xhat, uhat : sequence of n ndarrays, entry ``i`` of shape (eta_i * N,)
            Agent ``i``'s estimates of its k-hop neighbours, ascending (eq. (4)).
        omega, theta, pi : ndarray, shape (n,)
            Per-agent gains ``omega_j, theta_j, pi_j`` (eqs. (15), (44)); agent
            ``i`` applies the gains of the agent it estimates.
        G : ndarray, shape (N, N)
            Symmetric positive definite.
        A : ndarray, shape (N, N), optional
            Linear part of the dynamics (eq. (1)); None means no linear term.
        f : callable, optional
            Nonlinear drift, ``f(v)`` of shape (N,) for ``v`` of shape (N,)
            (eq. (1)); applied blockwise, eq. (13).

        Returns
        -------
        xhat_dot, uhat_dot : lists of n ndarrays, entry ``i`` of shape (eta_i * N,)
        """
        omega = self._check_gain(omega, "omega")
        theta = self._check_gain(theta, "theta")
        pi = self._check_gain(pi, "pi")
        G = np.asarray(G, dtype=float)
        if G.shape != (self.dim, self.dim):
            raise ValueError(f"G must have shape ({self.dim}, {self.dim}), got {G.shape}")
        if A is not None:
            A = np.asarray(A, dtype=float)
            if A.shape != (self.dim, self.dim):
                raise ValueError(f"A must have shape ({self.dim}, {self.dim}), got {A.shape}")
        mats = self._block_matrices(omega, theta, pi, G, A)
        xhat = self._check_local(xhat)
        uhat = self._check_local(uhat)
        xi = self.xi(x, xhat)  # eq. (12)
        rho = self.xi(u, uhat)  # eq. (44)
        N = self.dim
        xhat_dot, uhat_dot = [], []
        for i in range(self.n):
            G_xi = mats["G"][i] @ xi[i]  # G^i xi^i
            # eq. (12): Omega^i G^i xi^i + Theta^i sign(G^i xi^i) + uhat^i
            rate = mats["Omega"][i] @ G_xi + mats["Theta"][i] @ sign(G_xi) + uhat[i]
            if A is not None:
                rate = rate + mats["A"][i] @ xhat[i]  # eq. (12): + A^i xhat^i
            if f is not None:
                # eq. (13): f(xhat^i) = [f(xhat^i_{n_1^i})^T, ..., f(xhat^i_{n_eta_i^i})^T]^T
                blocks = [f(xhat[i][p * N : (p + 1) * N]) for p in range(self.eta[i])]
                rate = rate + (np.concatenate(blocks) if blocks else np.zeros(0))
            xhat_dot.append(rate)
            uhat_dot.append(mats["Pi"][i] @ sign(rho[i]))  # eq. (44): Pi^i sign(rho^i)
        return xhat_dot, uhat_dot

    def euler_step(
        self,
        x: np.ndarray,
        u: np.ndarray,
        xhat: Sequence[np.ndarray],
        uhat: Sequence[np.ndarray],
        dt: float,
        omega: np.ndarray,
        theta: np.ndarray,
        pi: np.ndarray,
        G: np.ndarray,
        A: np.ndarray | None = None,
        f: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """One forward-Euler step of both observers: ``v+ = v + dt * v'`` with (12), (44).

        Parameters
        ----------
        x, u, xhat, uhat, omega, theta, pi, G, A, f
            As in :meth:`rates`.
        dt : float
            Step length.

        Returns
        -------
        xhat_new, uhat_new : lists of n ndarrays, entry ``i`` of shape (eta_i * N,)
        """
        xhat_dot, uhat_dot = self.rates(x, u, xhat, uhat, omega, theta, pi, G, A=A, f=f)
        xhat_new = [xh + dt * d for xh, d in zip(xhat, xhat_dot, strict=True)]
        uhat_new = [uh + dt * d for uh, d in zip(uhat, uhat_dot, strict=True)]
        return xhat_new, uhat_new

    # ------------------------------------------------------------- checks
    def _check_global(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n * self.dim,):
            raise ValueError(
                f"stacked vector must have shape ({self.n * self.dim},), got {x.shape}"
            )
        return x

    def _check_local(self, xhat: Sequence[np.ndarray]) -> list[np.ndarray]:
        if len(xhat) != self.n:
            raise ValueError(f"need one estimate vector per agent ({self.n}), got {len(xhat)}")
        out = []
        for i, v in enumerate(xhat):
            v = np.asarray(v, dtype=float)
            if v.shape != (self.eta[i] * self.dim,):
                raise ValueError(
                    f"estimates of agent {i} must have shape ({self.eta[i] * self.dim},), "
                    f"got {v.shape}"
                )
            out.append(v)
        return out

    def _check_gain(self, g: np.ndarray, name: str) -> np.ndarray:
        g = np.asarray(g, dtype=float)
        if g.shape != (self.n,):
            raise ValueError(f"{name} must have shape ({self.n},), got {g.shape}")
        return g
