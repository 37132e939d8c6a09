"""One agent's closed loop, stepped from the values its neighbours sent: no transport here.

:class:`AgentRuntime` holds exactly what an agent holds (its state and
input, its estimates, and the last values each neighbour sent it) and turns
messages in into messages out.  The in-process engine
(:mod:`khop.engines.deploy.engine`) and the deployed agent (:mod:`khop.engines.deploy.node`)
drive the same object, so they compute the same floats; how they move the
values between agents is theirs.

A synchronous round ``r`` (see :mod:`khop.engines.deploy.plan` for the messages)::

    send state_values(r)        ->  every neighbour's take(STATE, r, ...)
    after_states(r)             (completes the observers' step r - 1, computes u_i(r))
    send input_values(r)        ->  every neighbour's take(INPUT, r, ...)
    after_inputs(r)             (the plant's step: x_i(r + 1))

and a final ``send state_values(R); after_states(R)`` completes the last
step, so the recorded sample at ``R`` has its input, as in
:func:`khop.engines.local.integrate`.  An asynchronous step is ``control()``,
send ``full_values()``, ``advance()``, with whatever each neighbour sent
last (a zero-order hold).
"""

from __future__ import annotations

import numpy as np

from khop.control.agent import Message
from khop.engines.deploy.plan import AgentPlan
from khop.engines.deploy.wire import Kind

__all__ = ["AgentRuntime"]


class AgentRuntime:
    """Agent ``plan.index``'s state, estimates and the last values from each neighbour.

    Attributes
    ----------
    x : ndarray, shape (N,)
        Its state.
    u : ndarray, shape (m,)
        Its input (None until the first ``control``).
    xhat : ndarray, shape (eta, N)
    uhat : ndarray, shape (eta, m)
        Its estimates, one row per target of ``plan.targets``.
    """

    def __init__(self, plan: AgentPlan):
        self.plan = plan
        dim, m = plan.dim, plan.input_dim
        d = len(plan.links)
        self.x = plan.x0.copy()
        self.u: np.ndarray | None = None
        self.xhat = plan.xhat0.copy()
        self.uhat = plan.uhat0.copy()
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # x_i, u_i of round r - 1
        # The last values each neighbour sent, by position in plan.neighbours.
        self.peer_x = np.zeros((d, dim))
        self.peer_u = np.zeros((d, m))
        self.relay_x = [np.zeros((len(k.relay_in), dim)) for k in plan.links]
        self.relay_u = [np.zeros((len(k.relay_in), m)) for k in plan.links]
        self.est_x = [np.zeros((len(k.shared), dim)) for k in plan.links]
        self.est_u = [np.zeros((len(k.shared), m)) for k in plan.links]

    # ------------------------------------------------------------ out
    def state_values(self, round: int) -> list[np.ndarray]:
        """``STATE`` values for each link, in neighbour order."""
        if round == 0:
            return [self.x for _ in self.plan.links]
        return [np.concatenate([self.x, *self.peer_u[k.relay_out]]) for k in self.plan.links]

    def input_values(self, round: int) -> list[np.ndarray]:
        """``INPUT`` values for each link, in neighbour order."""
        return [
            np.concatenate(
                [self.u, *self.peer_x[k.relay_out], *self.xhat[k.shared_rows],
                 *self.uhat[k.shared_rows]]
            )
            for k in self.plan.links
        ]  # fmt: skip

    def full_values(self) -> list[np.ndarray]:
        """``FULL`` values for each link (asynchronous mode), in neighbour order."""
        return [
            np.concatenate(
                [self.x, self.u, *self.peer_x[k.relay_out], *self.peer_u[k.relay_out],
                 *self.xhat[k.shared_rows], *self.uhat[k.shared_rows]]
            )
            for k in self.plan.links
        ]  # fmt: skip

    # ------------------------------------------------------------- in
    def take(self, kind: Kind, position: int, round: int, values: np.ndarray) -> None:
        """Keep the values neighbour ``plan.neighbours[position]`` sent.

        ``values`` must have the link's size for ``kind`` and ``round``
        (:meth:`Link.floats` with ``incoming=True``; the receiver checks).
        """
        dim, m, link = self.plan.dim, self.plan.input_dim, self.plan.links[position]
        relays, shared = len(link.relay_in), len(link.shared)
        if kind == Kind.STATE:
            self.peer_x[position] = values[:dim]
            if round > 0:
                self.relay_u[position] = values[dim:].reshape(-1, m)
        elif kind == Kind.INPUT:
            self.peer_u[position] = values[:m]
            at = m + relays * dim
            self.relay_x[position] = values[m:at].reshape(-1, dim)
            self.est_x[position] = values[at : at + shared * dim].reshape(-1, dim)
            self.est_u[position] = values[at + shared * dim :].reshape(-1, m)
        elif kind == Kind.FULL:
            self.peer_x[position] = values[:dim]
            self.peer_u[position] = values[dim : dim + m]
            at = dim + m
            self.relay_x[position] = values[at : at + relays * dim].reshape(-1, dim)
            at += relays * dim
            self.relay_u[position] = values[at : at + relays * m].reshape(-1, m)
            at += relays * m
            self.est_x[position] = values[at : at + shared * dim].reshape(-1, dim)
            self.est_u[position] = values[at + shared * dim :].reshape(-1, m)

    # ---------------------------------------------------------- steps
    def after_states(self, round: int) -> None:
        """Every neighbour's ``STATE`` of ``round`` is in: finish step ``round - 1``, then ``u``."""
        if round > 0:
            self._observe(*self._prev)
        self.control()

    def after_inputs(self, round: int) -> None:
        """Every neighbour's ``INPUT`` of ``round`` is in: step the plant to ``round + 1``."""
        self._prev = (self.x, self.u)
        self.x = self._plant_step()

    def control(self) -> None:
        """``u_i`` from its state, the neighbours' last states and its estimates."""
        self.u = self.plan.law.input(self.x, self.peer_x, self.xhat)

    def advance(self) -> None:
        """One asynchronous step: observers and plant, with the values held now."""
        self._observe(self.x, self.u)
        self.x = self._plant_step()

    def _plant_step(self) -> np.ndarray:
        """``x_i + dt (f_i(x_i) + A_i x_i + B_i u_i)`` with its own model, shape (N,)."""
        x_dot = self.plan.model.rate(self.x[None], self.u[None])[0]
        return self.x + self.plan.dt * x_dot

    def _observe(self, x: np.ndarray, u: np.ndarray) -> None:
        """The observers' Euler step from the held values (:meth:`AgentObserver.rates`)."""
        plan = self.plan
        messages = []
        for p, link in enumerate(plan.links):
            relayed = {
                int(m): (self.relay_x[p][a], self.relay_u[p][a])
                for a, m in enumerate(link.relay_in)
            }
            estimates = {
                int(l): (self.est_x[p][b], self.est_u[p][b]) for b, l in enumerate(link.shared)
            }
            if relayed or estimates:
                messages.append(
                    Message(link.peer, plan.index, self.peer_x[p], self.peer_u[p], relayed,
                            estimates)
                )  # fmt: skip
        xhat_dot, uhat_dot = plan.observer.rates(x, u, self.xhat, self.uhat, messages)
        self.xhat = self.xhat + plan.dt * xhat_dot
        self.uhat = self.uhat + plan.dt * uhat_dot
