"""Running a scenario and what comes out: result objects, reports and files.

:func:`simulate` runs a scenario and returns a :class:`SimulationResult`;
:func:`analyze` and :func:`design` return the plain dicts that the CLI prints
as tables or JSON.  Files are written atomically: each goes to a temporary
name in the same folder and is renamed into place only when complete, so an
interrupted run never leaves a half-written file under the final name.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from khop import __version__
from khop.errors import KhopInputError
from khop.fileio import atomic_write, check_writable, write_json
from khop.integrate import Trajectory, integrate
from khop.scenario import Scenario, System, round_down

__all__ = [
    "SimulationResult",
    "analyze",
    "converged_at",
    "reached_at",
    "recommended_steps",
    "design",
    "error_norms",
    "simulate",
]


# ------------------------------------------------------------------ helpers
def _label(v):
    """A label as JSON/NetCDF can store it (numpy ints to int)."""
    return int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else v


def _num(v) -> float | None:
    """A float for JSON, ``None`` for None, NaN or infinity."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def error_norms(structure, true: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Norm of all estimation errors *of* each agent, over time.

    Parameters
    ----------
    structure : PairStructure
    true : ndarray, shape (n_samples, n, N)
    estimate : ndarray, shape (n_samples, n_pairs, N)

    Returns
    -------
    ndarray, shape (n_samples, n)
        ``||x~_l(t)||``: zero for agents nobody estimates.
    """
    err2 = ((true[:, structure.target] - estimate) ** 2).sum(axis=-1)
    out = np.zeros(true.shape[:2])
    np.add.at(out, (slice(None), structure.target), err2)
    return np.sqrt(out)


def reached_at(t: np.ndarray, error: np.ndarray, tolerance: float) -> np.ndarray:
    """First recorded time each error is below ``tolerance``, shape (m,); NaN if never."""
    below = error < tolerance
    out = np.full(error.shape[1], np.nan)
    hit = below.any(axis=0)
    out[hit] = t[np.argmax(below[:, hit], axis=0)]
    return out


#: "Exactly zero", relative to the largest magnitude of the estimated quantity:
#: what the implicit method reaches and forward Euler never does.
EXACT_RTOL = 1e-12


def converged_at(t: np.ndarray, error: np.ndarray, tolerance: float) -> np.ndarray:
    """First recorded time after which each error stays below ``tolerance``.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
    error : ndarray, shape (n_samples, m)

    Returns
    -------
    ndarray, shape (m,)
        NaN where the error is not below tolerance at the end.
    """
    above = error >= tolerance
    last_above = np.where(
        above.any(axis=0), above.shape[0] - 1 - np.argmax(above[::-1], axis=0), -1
    )
    out = np.full(error.shape[1], np.nan)
    ok = last_above < len(t) - 1
    out[ok] = t[last_above[ok] + 1]
    return out


# ------------------------------------------------------------------ reports
def analyze(scenario: Scenario, system: System | None = None) -> dict:
    """The k-hop structure: neighbourhoods, pairs and the spectrum of each ``M_l``.

    Returns
    -------
    dict
        ``{"n", "k", "scheme", "pairs", "agents": [{"label", "neighbors", "khop",
        "estimated_by", "M_eigmin", "M_eigmax"}]}``; ``khop`` lists the agents
        that ``label`` estimates, ``estimated_by`` those that estimate it, and
        the eigenvalues are those of ``M_label`` (null when nobody does).
    """
    system = system or scenario.build()
    st = system.structure
    labels = st.network.labels
    agents = []
    for i in range(st.network.n):
        agents.append(
            {
                "label": _label(labels[i]),
                "neighbors": [_label(labels[j]) for j in st.network.neighbors(i)],
                "khop": [_label(labels[j]) for j in st.targets_of(i)],
                "estimated_by": [_label(labels[j]) for j in st.estimator[st.block(i)]],
                "M_eigmin": _num(st.eig_min[i]),
                "M_eigmax": _num(st.eig_max[i]),
            }
        )
    return {
        "scenario": scenario.name,
        "n": st.network.n,
        "k": st.k,
        "scheme": st.scheme,
        "edges": len(st.network.edges),
        "pairs": st.n_pairs,
        "agents": agents,
    }


def design(scenario: Scenario, system: System | None = None) -> dict:
    """The observer design: ``G``, each gain beside its bound, time bounds, step bound.

    Time bounds use the scenario's initial conditions (``x0`` and the
    estimates' starting values, and the controller's initial input).

    Returns
    -------
    dict
        ``{"G", "G_condition", "euler_dt_max", "plant_dt_max",
        "recommended_dt": {"euler", "implicit"}, "dt", "agents": [{"label",
        "omega", "omega_min", "theta", "theta_min", "pi", "pi_min",
        "Tx_bound", "Tu_bound", ...}]}``
    """
    system = system or scenario.build()
    d, st = system.design, system.structure
    init = scenario.initial_state(st)
    u0 = system.loop.input(init.x, init.xhat)
    ex0 = error_norms(st, init.x[None], init.xhat[None])[0]
    eu0 = error_norms(st, u0[None], init.uhat[None])[0]
    tx, tu = d.state_time_bound(ex0), d.input_time_bound(eu0)
    plant = system.plant_dt_max()
    recommended = recommended_steps(d, plant, scenario.simulation.tolerance)
    labels = st.network.labels
    agents = []
    for i in range(st.network.n):
        agents.append(
            {
                "label": _label(labels[i]),
                "estimators": int(d.block_size[i]),
                "M_eigmin": _num(d.eig_min[i]),
                "M_eigmax": _num(d.eig_max[i]),
                "omega": float(d.omega[i]),
                "omega_min": _num(d.omega_min[i]),
                "theta": float(d.theta[i]),
                "theta_min": _num(d.theta_min[i]),
                "pi": float(d.pi[i]),
                "pi_min": _num(d.pi_min[i]),
                "phi": _num(d.phi[i]),
                "psi": _num(d.psi[i]),
                "Tx_bound": _num(tx[i]),
                "Tu_bound": _num(tu[i]),
            }
        )
    return {
        "scenario": scenario.name,
        "scheme": st.scheme,
        "G": d.G.tolist(),
        "G_condition": d.g_condition,
        "lipschitz": d.lipschitz,
        "input_bound": d.input_bound,
        "input_rate_bound": d.input_rate_bound,
        "euler_dt_max": _num(d.euler_dt_max),
        "plant_dt_max": _num(plant),
        "recommended_dt": recommended,
        "dt": scenario.simulation.dt,
        "method": scenario.simulation.method,
        "warnings": list(d.warnings),
        "agents": agents,
    }


def recommended_steps(design, plant_bound: float, tolerance: float) -> dict[str, float]:
    """The step each method is recommended to run with.

    * ``euler``: half of the smaller stability bound (observers, plant), and
      small enough that the chattering floors stay below half the tolerance:
      the state error's, measured at about ``1.1 theta_max dt`` on the paper's
      scenario (``dt <= tolerance / (2.2 theta_max)``), and the input
      error's, measured at about ``4 pi_max dt`` (``dt <= tolerance / (8
      pi_max)``).
    * ``implicit``: the observers impose no bound; a tenth of the plant's
      bound keeps the plant's explicit step accurate.

    Each is rounded down to two significant digits.
    """
    theta_max = float(np.max(design.theta, initial=0.0))
    pi_max = float(np.max(design.pi, initial=0.0))
    floor_dt = tolerance / (2.2 * theta_max) if theta_max > 0 else np.inf
    input_floor_dt = tolerance / (8.0 * pi_max) if pi_max > 0 else np.inf
    euler = min(0.5 * design.euler_dt_max, 0.5 * plant_bound, floor_dt, input_floor_dt)
    implicit = 0.1 * plant_bound
    return {"euler": round_down(euler), "implicit": round_down(implicit)}


# ------------------------------------------------------------------ results
@dataclass(frozen=True, slots=True, eq=False)
class SimulationResult:
    """A finished run: the scenario, its built system and the recorded trajectory.

    Use :meth:`to_xarray` for the data, :meth:`summary` for the measured
    convergence against the theorems' bounds, :meth:`plot` for figures and
    :meth:`save` to write them all.
    """

    scenario: Scenario
    system: System
    trajectory: Trajectory
    centralised: bool = False
    # The summary is read by save(), the CLI and the report: compute it once.
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def t(self) -> np.ndarray:
        """Recorded times, shape (n_samples,)."""
        return self.trajectory.t

    def state_errors(self) -> np.ndarray:
        """``||x~_l(t)||`` for every agent ``l``, shape (n_samples, n)."""
        tr = self.trajectory
        return error_norms(self.system.structure, tr.x, tr.xhat)

    def input_errors(self) -> np.ndarray:
        """``||u~_l(t)||`` for every agent ``l``, shape (n_samples, n)."""
        tr = self.trajectory
        return error_norms(self.system.structure, tr.u, tr.uhat)

    def objective_errors(self) -> np.ndarray:
        """The objective error over time, shape (n_samples,) (DESIGN.md section 3)."""
        return self.system.controller.objective_error(self.trajectory.x)

    def summary(self) -> dict:
        """Measured convergence per agent beside Theorem 1 and 2's bounds.

        Returns
        -------
        dict
            ``{"scenario", "method", "dt", "T", "tolerance", "objective",
            "objective_error_final", "agents": [{"label",
            "state_error_initial", "state_error_final", "state_converged_at",
            "Tx_bound", "input_error_final", "input_converged_at",
            "Tu_bound", ...}]}``; ``*_converged_at`` is null if the error is
            not below tolerance at the end.  The events per agent:
            ``*_reached_at`` (first time below tolerance), ``*_stays_below``
            (whether it never rises above again), and ``*_exact_at`` (first
            time after which the error stays below ``EXACT_RTOL`` times the
            largest state or input magnitude: exact zero to round-off).
        """
        if "summary" not in self._cache:
            self._cache["summary"] = self._summary()
        return copy.deepcopy(self._cache["summary"])

    def _summary(self) -> dict:
        sc, d = self.scenario, self.system.design
        tol = sc.simulation.tolerance
        ex, eu = self.state_errors(), self.input_errors()
        tx, tu = d.state_time_bound(ex[0]), d.input_time_bound(eu[0])
        cx, cu = converged_at(self.t, ex, tol), converged_at(self.t, eu, tol)
        rx, ru = reached_at(self.t, ex, tol), reached_at(self.t, eu, tol)
        tr = self.trajectory
        zx = converged_at(self.t, ex, EXACT_RTOL * max(np.abs(tr.x).max(), 1e-300))
        zu = converged_at(self.t, eu, EXACT_RTOL * max(np.abs(tr.u).max(), 1e-300))
        labels = self.system.structure.network.labels
        agents = []
        for i in range(len(labels)):
            agents.append(
                {
                    "label": _label(labels[i]),
                    "estimators": int(d.block_size[i]),
                    "state_error_initial": float(ex[0, i]),
                    "state_error_max": float(ex[:, i].max()),
                    "state_error_final": float(ex[-1, i]),
                    "state_converged_at": _num(cx[i]),
                    "Tx_bound": _num(tx[i]),
                    "state_within_bound": _within(cx[i], tx[i]),
                    "state_reached_at": _num(rx[i]),
                    "state_stays_below": bool(rx[i] == cx[i]),
                    "state_exact_at": _num(zx[i]),
                    "state_exact_within_bound": _within(zx[i], tx[i]),
                    "input_error_initial": float(eu[0, i]),
                    "input_error_max": float(eu[:, i].max()),
                    "input_error_final": float(eu[-1, i]),
                    "input_converged_at": _num(cu[i]),
                    "Tu_bound": _num(tu[i]),
                    "input_within_bound": _within(cu[i], tu[i]),
                    "input_reached_at": _num(ru[i]),
                    "input_stays_below": bool(ru[i] == cu[i]),
                    "input_exact_at": _num(zu[i]),
                    "input_exact_within_bound": _within(zu[i], tu[i]),
                }
            )
        obj = self.objective_errors()
        return {
            "scenario": sc.name,
            "scheme": self.system.structure.scheme,
            "controller_feed": "true states (centralised)" if self.centralised else "observers",
            "method": sc.simulation.method,
            "dt": sc.simulation.dt,
            "T": sc.simulation.T,
            "steps": self.trajectory.steps,
            "wall_time": self.trajectory.wall_time,
            "tolerance": tol,
            "objective": sc.controller["type"],
            "objective_error_initial": float(obj[0]),
            "objective_error_final": float(obj[-1]),
            "objective_converged_at": _num(converged_at(self.t, obj[:, None], tol)[0]),
            "khop_version": __version__,
            "agents": agents,
        }

    def to_xarray(self):
        """The run as an ``xarray.Dataset`` (dims ``time, agent, component, pair``).

        Variables ``x, u (time, agent, component)``, ``xhat, uhat (time, pair,
        component)`` with coords ``estimator(pair)`` and ``target(pair)``;
        derived ``state_error, input_error (time, agent)`` and
        ``objective_error (time)``; the scenario text and the gains in attrs.
        """
        import xarray as xr

        st, d, tr = self.system.structure, self.system.design, self.trajectory
        labels = _coord_labels(st.network.labels)
        coords = {
            "time": tr.t,
            "agent": labels,
            "component": np.arange(tr.x.shape[-1]),
            "pair": np.arange(st.n_pairs),
            "estimator": ("pair", labels[st.estimator]),
            "target": ("pair", labels[st.target]),
        }
        ds = xr.Dataset(
            {
                "x": (("time", "agent", "component"), tr.x),
                "u": (("time", "agent", "component"), tr.u),
                "xhat": (("time", "pair", "component"), tr.xhat),
                "uhat": (("time", "pair", "component"), tr.uhat),
                "state_error": (("time", "agent"), self.state_errors()),
                "input_error": (("time", "agent"), self.input_errors()),
                "objective_error": (("time",), self.objective_errors()),
                "omega": (("agent",), d.omega),
                "theta": (("agent",), d.theta),
                "pi": (("agent",), d.pi),
                "omega_min": (("agent",), d.omega_min),
                "theta_min": (("agent",), d.theta_min),
                "pi_min": (("agent",), d.pi_min),
            },
            coords=coords,
        )
        sc = self.scenario
        ds.attrs.update(
            {
                "title": f"khop run of scenario {sc.name}",
                "scenario_name": sc.name,
                "scenario": sc.text,
                "scheme": st.scheme,
                "method": sc.simulation.method,
                "dt": sc.simulation.dt,
                "T": sc.simulation.T,
                "k": st.k,
                "tolerance": sc.simulation.tolerance,
                "objective": sc.controller["type"],
                "G": d.G.ravel(),
                "G_shape": np.array(d.G.shape),
                "input_bound": d.input_bound,
                "input_rate_bound": d.input_rate_bound,
                "euler_dt_max": d.euler_dt_max,
                "khop_version": __version__,
            }
        )
        ds["time"].attrs["units"] = "s"
        return ds

    def plot(self) -> dict:
        """Figures in the manner of the paper's: ``{"states", "errors", "inputs", "objective"}``."""
        from khop.plotting import plot_run

        return plot_run(self.to_xarray())

    def save(self, folder: str | Path, *, figures: bool = True) -> dict[str, Path]:
        """Write ``results.nc``, ``summary.json`` and ``figures/*.png`` atomically.

        Returns
        -------
        dict
            What was written: name -> path.
        """
        folder = Path(folder)
        check_writable(folder)
        written: dict[str, Path] = {}
        nc = folder / "results.nc"
        ds = self.to_xarray()
        atomic_write(nc, lambda p: ds.to_netcdf(p, engine="netcdf4"))
        written["results"] = nc
        written["summary"] = write_json(folder / "summary.json", self.summary())
        if figures:
            from khop.plotting import plot_run, save_figures

            written.update(save_figures(plot_run(ds), folder / "figures"))
        return written


def _within(measured: float, bound: float) -> bool | None:
    if math.isnan(bound):
        return None
    if math.isnan(measured):
        return False
    return bool(measured <= bound)


def _coord_labels(labels) -> np.ndarray:
    """Labels as a homogeneous array: ints stay ints, anything else becomes str."""
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in labels):
        return np.array(labels, dtype=np.int64)
    return np.array([str(v) for v in labels], dtype=object)


def simulate(
    scenario: Scenario,
    *,
    scheme: str | None = None,
    centralised: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run a scenario: build, check the step, integrate.

    Parameters
    ----------
    scenario : Scenario
    scheme : {"khop", "predecessor"}, optional
        Override the scenario's observer scheme.
    centralised : bool
        Feed the controller true states everywhere (the reference run); the
        observers still run alongside.
    progress : callable, optional
        ``progress(done, total)``, called now and then.

    Raises
    ------
    KhopInputError
        If ``dt`` is above a stability bound that applies (the observers'
        explicit-Euler bound, the plant's), if the recorded samples would not
        fit in memory, or if the run diverges.
    """
    system = scenario.build(scheme)
    scenario.check_step(system)
    scenario.check_recording(system.structure)
    sim = scenario.simulation
    loop = dataclasses.replace(system.loop, centralised=True) if centralised else system.loop
    try:
        trajectory = integrate(
            loop,
            scenario.initial_state(system.structure),
            sim.T,
            sim.dt,
            record_every=sim.record_every,
            method=sim.method,
            progress=progress,
        )
    except KhopInputError as exc:  # a diverging run: say which scenario
        raise KhopInputError(f"{scenario.source}: {exc}") from None
    return SimulationResult(scenario, system, trajectory, centralised=centralised)
