"""Disturbances on the agents' plants: ``x_i' = f(x_i) + A x_i + u_i + d_i(t)``.

The paper's analysis assumes exact dynamics; ``[agents] disturbance`` adds
an input ``d_i(t)`` that the plants feel and the observers know nothing of
(their model stays ``f(xhat) + A xhat + uhat``).  Four shapes, each with an
amplitude ``a`` (one number, or one per component):

* ``constant``: ``d = a``;
* ``sinusoid``: ``d = a sin(2 pi f t)``;
* ``noise``: ``d`` Gaussian with standard deviation ``a``, drawn afresh each
  step and held over it (seeded; its effect shrinks with ``dt`` like that of
  any zero-mean input held over a step);
* ``step``: ``d = 0`` before ``t = at``, ``a`` from then on.

Several disturbances (a list of tables) add up.  What the analysis says of
``d`` is in docs/design-notes.md ("Disturbances").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError
from khop.scenario.schema import DisturbanceSpec

__all__ = ["Disturbances", "disturbances_of"]


@dataclass(frozen=True, slots=True, eq=False)
class _Term:
    kind: str
    rows: np.ndarray  # agents it acts on, shape (m,)
    amplitude: np.ndarray  # shape (N,)
    frequency: float
    at: float
    seed: int


@dataclass(frozen=True, slots=True, eq=False)
class Disturbances:
    """The disturbances of a run, evaluated step by step (:meth:`runtime`).

    Attributes
    ----------
    n, dim : int
    terms : tuple
        One per table, with its agents as indices.
    """

    n: int
    dim: int
    terms: tuple[_Term, ...]

    def runtime(self):
        """A fresh evaluator ``d(k, t) -> ndarray (n, N)``, its noise streams seeded anew.

        Called once per step, ``k = 0, 1, ...`` in order (the noise draws one
        value per step and agent).
        """
        streams = [np.random.default_rng([term.seed, i]) for i, term in enumerate(self.terms)]

        def at(k: int, t: float) -> np.ndarray:
            d = np.zeros((self.n, self.dim))
            for term, rng in zip(self.terms, streams, strict=True):
                if term.kind == "constant":
                    d[term.rows] += term.amplitude
                elif term.kind == "sinusoid":
                    d[term.rows] += term.amplitude * np.sin(2 * np.pi * term.frequency * t)
                elif term.kind == "step":
                    if t >= term.at:
                        d[term.rows] += term.amplitude
                else:  # noise
                    d[term.rows] += term.amplitude * rng.standard_normal((len(term.rows), self.dim))
            return d

        return at

    def constant_part(self) -> np.ndarray:
        """The sum of the constant disturbances (steps included, as from their start), (n, N)."""
        d = np.zeros((self.n, self.dim))
        for term in self.terms:
            if term.kind in ("constant", "step"):
                d[term.rows] += term.amplitude
        return d


def disturbances_of(given, labels, dim: int) -> Disturbances | None:
    """The :class:`Disturbances` of ``[agents] disturbance`` (a table, a list or None).

    Raises
    ------
    KhopInputError
        For an agent that is not one of ``labels``.
    """
    if given is None:
        return None
    tables = (given,) if isinstance(given, DisturbanceSpec) else tuple(given)
    if not tables:
        return None
    index = {lab: i for i, lab in enumerate(labels)}
    terms = []
    for table in tables:
        named = table.agents if table.agents is not None else labels
        missing = [lab for lab in named if lab not in index]
        if missing:
            raise KhopInputError(
                f"[agents] disturbance.agents: {missing[0]!r} is not an agent of [network]"
            )
        amplitude = np.broadcast_to(np.asarray(table.amplitude, dtype=float), (dim,)).copy()
        terms.append(
            _Term(
                table.type,
                np.array([index[lab] for lab in named], dtype=np.intp),
                amplitude,
                float(table.frequency),
                float(table.at),
                int(table.seed),
            )
        )
    return Disturbances(len(labels), dim, tuple(terms))
