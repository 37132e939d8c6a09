"""The k-hop observer beside its predecessor and the centralised reference.

:func:`compare` runs one scenario three times from the same initial
conditions: with the paper's k-hop observer (``scheme = "khop"``), with the
earlier observer it improves on (``scheme = "predecessor"``: every agent of
the closed k-hop ball of ``l`` estimates ``x_l``, only ``l`` pinned), and with
the controller fed true states everywhere (the centralised reference).  The
:class:`Comparison` it returns reports, per scheme, the spectra of the
``M_l``, the designed gains, the convergence-time bounds beside the measured
times, how many estimates each agent stores and how many floats it sends per
step, and how far the observer-fed runs end from the reference.

The communication accounting (what each scheme stores and sends) is in
:mod:`khop.control.agent`, next to the messages it counts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from msgspec import UNSET

from khop import __version__
from khop.control.agent import COMMUNICATION_RULE, CommunicationLoad, communication_load
from khop.engines.run import simulate
from khop.errors import KhopInputError
from khop.results.files import atomic_write, write_json
from khop.results.folder import write_folder
from khop.results.result import SimulationResult
from khop.results.summaries import design_report, label
from khop.scenario.spec import Scenario
from khop.studies.catalogue import COMPARE_JSON
from khop.studies.contracts import (
    CentralisedAgent,
    CentralisedScheme,
    ComparisonReport,
    FinalGap,
    GainMax,
    ObserverAgent,
    ObserverScheme,
    RunGap,
    Schemes,
    Send,
)
from khop.system import System, build_system

__all__ = ["SCHEME_NAMES", "Comparison", "compare"]

#: The three runs of a comparison, in report order.
SCHEME_NAMES = ("khop", "predecessor", "centralised")


def _centralised_links(result: SimulationResult) -> tuple[np.ndarray, np.ndarray]:
    """Directed task links ``j -> i``: the reference reads every task neighbour's state."""
    edges = result.system.controller.task_edges
    return np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]


# --------------------------------------------------------------- helpers
def _gap(x: np.ndarray, reference: np.ndarray, objective: str) -> RunGap:
    """How far one final configuration lies from the reference's.

    Parameters
    ----------
    x, reference : ndarray, shape (n, N)
        Final states.
    """
    dist = np.linalg.norm(x - reference, axis=1)
    mean = float(np.linalg.norm(x.mean(axis=0) - reference.mean(axis=0)))
    return RunGap(
        max_agent_distance=float(dist.max()),
        agent_distance=tuple(float(d) for d in dist),
        mean_distance=mean,
        # Both runs agree on a point; the gap between the two is the shift.
        agreement_shift=mean if objective == "consensus" else UNSET,
    )


#: An observer-fed agent's row takes these from its design row, and the next from its
#: summary row, as they are (compare.json says "as in khop design", "as in summary.json").
_FROM_DESIGN = ("estimators", "M_eigmin", "M_eigmax", "omega", "omega_min", "theta",
                "theta_min", "pi", "pi_min")  # fmt: skip
_FROM_SUMMARY = ("Tx_bound", "state_converged_at", "state_verdict", "state_verdict_reason",
                 "state_bound", "Txu_bound", "Tu_bound", "input_converged_at", "input_verdict",
                 "input_verdict_reason",
                 "theorem1_premise", "theorem2_premise", "state_error_final")  # fmt: skip


# --------------------------------------------------------------- comparison
@dataclass(frozen=True, slots=True, eq=False)
class Comparison:
    """Three runs of one scenario from the same initial conditions.

    Attributes
    ----------
    scenario : Scenario
    khop, predecessor : SimulationResult
        The observer-fed runs with each scheme.
    centralised : SimulationResult
        The reference: the controller fed true states everywhere.
    same_gains : bool
        Whether the predecessor ran with the k-hop design's gains (the
        paper's Remark compares the schemes at fixed gains) instead of its own.
    scenario_method : str or None
        The scenario's own method (``scenario`` says the one run); None: as ``scenario``.
    """

    scenario: Scenario
    khop: SimulationResult
    predecessor: SimulationResult
    centralised: SimulationResult
    same_gains: bool = False
    scenario_method: str | None = None
    # to_dict() is read by save(), plot(), the report and the CLI: build it once.
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def results(self) -> dict[str, SimulationResult]:
        """``{"khop", "predecessor", "centralised"}`` -> result, in report order."""
        return {name: getattr(self, name) for name in SCHEME_NAMES}

    def communication(self, scheme: str) -> CommunicationLoad:
        """The communication load of ``"khop"`` or ``"predecessor"``."""
        if scheme not in ("khop", "predecessor"):
            raise KhopInputError(f"no observer communication for {scheme!r}")
        result = getattr(self, scheme)
        team = result.system.team
        return communication_load(result.system.structure, team.dim, team.input_dim)

    def final_gap(self) -> FinalGap:
        """Final configurations of the observer-fed runs against the centralised one.

        Returns
        -------
        FinalGap
            ``reference`` ("centralised"), ``khop`` and ``predecessor``, each
            with ``max_agent_distance`` (``max_i ||x_i(T) - x_i^c(T)||`` over
            the full state), ``agent_distance`` (per agent), ``mean_distance``
            (between the two final means) and, for consensus,
            ``agreement_shift`` (the same number: how far the agreement point
            moved).
        """
        partial = [
            name
            for name, run in (("khop", self.khop), ("predecessor", self.predecessor))
            if not run.trajectory.full
        ] + ([] if self.centralised.trajectory.full else ["centralised"])
        if partial:
            raise KhopInputError(
                f"{self.scenario.source}: the {', '.join(partial)} run recorded full states for "
                "some agents only ([output] max_bytes); the final gap needs every agent's: raise "
                "[output] max_bytes or [simulation] record_every"
            )
        ref = self.centralised.trajectory.x[-1]
        kind = self.scenario.controller.type
        return FinalGap(
            reference="centralised",
            khop=_gap(self.khop.trajectory.x[-1], ref, kind),
            predecessor=_gap(self.predecessor.trajectory.x[-1], ref, kind),
        )

    def to_dict(self) -> ComparisonReport:
        """The comparison as its typed contract (``compare.json``).

        Returns
        -------
        ComparisonReport
            Frozen, built once, read as a dict (``["schemes"]["khop"]``) or by
            attribute (``.schemes.khop``), ``.to_dict()`` for plain builtins
            (:mod:`khop.studies.contracts`, docs/results.md): ``scenario,
            objective, ..., communication_rule, schemes (khop, predecessor,
            centralised), final_configuration_gap``; each scheme has
            ``estimates_total``, ``floats_per_step_total``,
            ``objective_error_final`` and ``agents``, one entry per agent
            with ``label``, ``M_eigmin``, ``M_eigmax``, the gains beside their
            bounds, ``Tx_bound``, ``state_converged_at``, ``Tu_bound``,
            ``input_converged_at``, ``estimates_stored``, ``floats_per_step``
            and ``sends`` (per neighbour: ``to``, ``floats``, ``own``,
            ``relayed``, ``estimates``, the last three in floats).
        """
        if "report" not in self._cache:
            self._cache["report"] = self._report()
        return self._cache["report"]

    def _report(self) -> ComparisonReport:
        sc = self.scenario
        gap = self.final_gap()
        return ComparisonReport(
            scenario=sc.name,
            objective=sc.controller.type,
            n=int(sc.network.n),
            k=int(sc.k),
            dim=int(self.khop.system.team.dim),
            input_dim=int(self.khop.system.team.input_dim),
            model=self.khop.system.team.name,
            method=sc.simulation.method,
            scenario_method=self.scenario_method or sc.simulation.method,
            dt=sc.simulation.dt,
            T=sc.simulation.T,
            tolerance=sc.simulation.tolerance,
            communication_rule=COMMUNICATION_RULE,
            gains="the k-hop design's, for both observer schemes"
            if self.same_gains
            else "each scheme's own design",
            schemes=Schemes(
                khop=self._observer_scheme("khop", gap.khop.agent_distance),
                predecessor=self._observer_scheme("predecessor", gap.predecessor.agent_distance),
                centralised=self._centralised_scheme(),
            ),
            final_configuration_gap=gap,
            khop_version=__version__,
        )

    def _observer_scheme(self, name: str, distances: tuple[float, ...]) -> ObserverScheme:
        """One observer-fed run; ``distances``: each agent's final distance to the reference."""
        result = getattr(self, name)
        summary = result.summary()
        des = design_report(result.system)
        load = self.communication(name)
        labels = result.system.structure.network.labels
        sent = load.floats_sent()
        item = load.dim + load.input_dim  # a state and an input: N + m floats
        agents = []
        rows = zip(summary.agents, des.agents, distances, strict=True)
        for i, (s, d, distance) in enumerate(rows):
            links = np.flatnonzero(load.sender == i)
            agents.append(
                ObserverAgent(
                    label=s.label,
                    **{key: getattr(d, key) for key in _FROM_DESIGN},
                    **{key: getattr(s, key) for key in _FROM_SUMMARY},
                    estimates_stored=int(load.estimates_stored[i]),
                    floats_per_step=int(sent[i]),
                    sends=tuple(
                        Send(
                            to=label(labels[load.receiver[e]]),
                            floats=int(load.floats[e]),
                            own=item,
                            relayed=item * int(load.relayed[e]),
                            estimates=item * int(load.shared_estimates[e]),
                        )
                        for e in links
                    ),
                    final_distance_to_centralised=distance,
                )
            )
        live = [a for a in agents if a.estimators]

        def slowest(times: list) -> float | None:
            # Null if some agent's estimates never settle below tolerance.
            return None if None in times else (max(times) if times else 0.0)

        # The price of speed: the largest gain of each kind over the targets.
        gain_max = {
            g: max((getattr(a, g) for a in live), default=0.0) for g in ("omega", "theta", "pi")
        }
        return ObserverScheme(
            scheme=name,
            controller_feed="observers",
            pairs=int(result.system.structure.n_pairs),
            estimates_total=int(load.estimates_total),
            floats_per_step_total=int(load.floats_total),
            objective_error_initial=summary.objective_error_initial,
            objective_error_final=summary.objective_error_final,
            objective_converged_at=summary.objective_converged_at,
            state_converged_max=slowest([a.state_converged_at for a in live]),
            input_converged_max=slowest([a.input_converged_at for a in live]),
            gain_max=GainMax(**gain_max),
            euler_dt_max=des.euler_dt_max,
            premises=summary.premises,
            warnings=des.warnings,
            agents=tuple(agents),
        )

    def _centralised_scheme(self) -> CentralisedScheme:
        result = self.centralised
        summary = result.summary()
        labels = result.system.structure.network.labels
        N = result.system.team.dim
        src, dst = _centralised_links(result)
        agents = []
        for i, s in enumerate(summary.agents):
            to = np.sort(dst[src == i])
            agents.append(
                CentralisedAgent(
                    label=s.label,
                    estimators=0,
                    M_eigmin=None,
                    M_eigmax=None,
                    Tx_bound=None,
                    state_converged_at=None,
                    estimates_stored=0,
                    floats_per_step=int(N * len(to)),
                    sends=tuple(
                        Send(to=label(labels[j]), floats=N, own=N, relayed=0, estimates=0)
                        for j in to
                    ),
                )
            )
        return CentralisedScheme(
            scheme="centralised",
            controller_feed="true states (centralised)",
            links="task edges, direct (not the communication graph)",
            pairs=0,
            estimates_total=0,
            floats_per_step_total=int(N * len(src)),
            objective_error_initial=summary.objective_error_initial,
            objective_error_final=summary.objective_error_final,
            objective_converged_at=summary.objective_converged_at,
            agents=tuple(agents),
        )

    # ----------------------------------------------------------- figures, files
    def plot(self) -> dict:
        """Figures: ``{"objective", "spectra", "communication", "convergence"}`` -> Figure.

        ``objective``: the objective error of the three runs over time (log
        axis); ``spectra``: ``lmin`` and ``lmax`` of each ``M_l`` per scheme;
        ``communication``: estimates stored and floats sent per step, per
        agent; ``convergence``: measured state convergence beside Theorem 1's
        bound, per target (log axis).
        """
        from khop.plotting import plot_compare

        return plot_compare(self)

    def save(self, folder: str | Path, *, figures: bool = True) -> dict[str, Path]:
        """Write ``compare.json``, ``figures/*.png`` and ``report.html``, swapped in whole.

        Returns
        -------
        dict
            What was written: name -> path.
        """
        from khop.report.run import compare_report, write_report

        def write(out: Path) -> dict[str, Path]:
            written: dict[str, Path] = {}
            written["compare"] = write_json(out / COMPARE_JSON, self.to_dict().to_dict())
            pngs: dict[str, bytes] = {}
            if figures:
                from khop.plotting import figure_png

                for name, fig in self.plot().items():
                    png = pngs[name] = figure_png(fig)
                    target = out / "figures" / f"{name}.png"
                    atomic_write(target, lambda p, png=png: p.write_bytes(png))
                    written[f"figures/{name}"] = target
            written["report"] = write_report(
                compare_report(self, figures=pngs if figures else {}), out / "report.html"
            )
            return written

        return write_folder(folder, write)


def compare(
    target: Scenario | System,
    *,
    progress: Callable[[int, int], None] | None = None,
    same_gains: bool = False,
    method: str | None = "implicit",
) -> Comparison:
    """Run a scenario with both observer schemes and the centralised reference.

    All three runs start from the scenario's ``x0`` and estimate starting
    values.  By default each observer scheme gets its own gains from the same
    design formulas (``"auto"`` gains follow each scheme's ``M_l``), so the
    predecessor's smaller ``lmin`` buys it larger gains.  With
    ``same_gains=True`` the predecessor runs with the k-hop design's gains
    (agents nobody estimates under the k-hop scheme keep the predecessor's
    own), the setting of the paper's Remark on fixed gains; gains below the
    predecessor's bounds then warn, and its bounds may not apply.

    Parameters
    ----------
    target : Scenario or System
        A scenario, or a system built from one (:func:`khop.build_system`),
        reused for its own scheme; the other scheme is built here.
    progress : callable, optional
        ``progress(done, total)`` over the three runs together.
    same_gains : bool
    method : {"implicit", "euler"} or None
        The time-stepping method of all three runs; None keeps the
        scenario's.  Implicit by default: forward Euler's chattering floor
        grows with the gains, so under Euler the scheme with the larger gains
        (the predecessor) may never reach the tolerance, a verdict on the
        discretisation rather than on the scheme.

    Returns
    -------
    Comparison

    Raises
    ------
    KhopInputError
        If a run is refused (e.g. the step is above one scheme's Euler bound);
        the message names the scheme.
    """
    # One system per observer scheme; the reference reuses the one of the
    # scenario's own scheme for its idle observers.
    given = {target.structure.scheme: target} if isinstance(target, System) else {}
    scenario = target.scenario if isinstance(target, System) else target
    try:
        systems = {"khop": given.get("khop") or build_system(scenario, scheme="khop")}
        own = _with_gains_of(scenario, systems["khop"]) if same_gains else scenario
        reuse = given.get("predecessor") if not same_gains else None
        systems["predecessor"] = reuse or build_system(own, scheme="predecessor")
    except KhopInputError as exc:
        raise exc.within("compare") from None
    own_method = scenario.simulation.method  # the report says it beside the one run
    if method is not None and method != own_method:
        try:
            systems = {name: sys.with_simulation(method=method) for name, sys in systems.items()}
        except KhopInputError as exc:
            raise exc.within("compare") from None
        scenario = systems["khop"].scenario
    systems["centralised"] = systems[scenario.observer.scheme]
    runs = {}
    for k, name in enumerate(SCHEME_NAMES):
        step = None
        if progress is not None:

            def step(done, total, k=k):
                progress(k * total + done, len(SCHEME_NAMES) * total)

        try:
            runs[name] = simulate(systems[name], centralised=name == "centralised", progress=step)
        except KhopInputError as exc:
            raise exc.within(f"compare, {name} run") from None
    return Comparison(scenario, **runs, same_gains=same_gains, scenario_method=own_method)


def _with_gains_of(scenario: Scenario, system: System) -> Scenario:
    """``scenario`` with the gains of ``system``'s design as explicit tables."""
    design, structure = system.design, system.structure
    labels = structure.network.labels
    estimated = np.flatnonzero(structure.block_sizes() > 0)
    tables = {
        name: {str(labels[i]): float(getattr(design, name)[i]) for i in estimated}
        for name in ("omega", "theta", "pi")
    }
    return scenario.replace(observer=tables)
