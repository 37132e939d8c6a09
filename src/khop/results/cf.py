"""What every variable of a results file means: the CF attributes both writers give.

A run's ``results.nc`` is written two ways: streamed, variable by variable
(:func:`khop.results.files.create_netcdf`), or whole from
:meth:`khop.results.result.SimulationResult.to_xarray`.  Both take every
variable's ``long_name``, ``units`` and ``description`` (and the time
coordinate's ``axis``) from :data:`VARIABLES`, and the
global attributes from :func:`global_attrs`, so that the two files cannot
differ in what they say.  The files follow the CF conventions
(:data:`CONVENTIONS`): units are UDUNITS strings, ``"1"`` for a quantity
without one.

khop's models carry no physical units: a state, an input, an estimate or
an error is in the scenario's own units (whatever its ``x0`` and dynamics
mean), written ``"1"``; only time is in seconds.  Counts, indices and
labels are ``"1"`` too.
"""

from __future__ import annotations

__all__ = ["CONVENTIONS", "REFERENCES", "VARIABLES", "describe", "global_attrs", "variable_attrs"]

#: The CF version the files follow.
CONVENTIONS = "CF-1.10"

#: The paper whose observers khop simulates (``references``).
REFERENCES = (
    'T. Zaccherini, S. Liu and D. V. Dimarogonas, "Communication-aware Multi-agent '
    'Systems Control Based on k-hop Distributed Observers"'
)

_STATE_UNITS = "in the scenario's own state units"
_INPUT_UNITS = "in the scenario's own input units"
_EDGE = "as an index along agent (0..n-1); source < target, the edges sorted by (source, target)"
_TASK = (
    "Task edges are undirected: the controllers of both ends use each other's state in "
    "their law, the true state when the two are 1-hop neighbours, else the estimate "
    "xhat^i_j of it that the k-hop observer of the controlling agent i keeps. "
)

#: name -> (long_name, units, description) of every variable a results file can hold.
VARIABLES: dict[str, tuple[str, str, str]] = {
    # ---- coordinates
    "time": ("simulated time", "s",
             "Time of each recorded sample since the run's start, every record_every * dt "
             "seconds of simulated time."),
    "agent": ("agent label", "1",
              "Each agent's label as the scenario gives it (integers, or strings); every "
              "agent axis of the file is in this order, agents indexed 0..n-1."),
    "component": ("state component index", "1",
                  "Index 0..N-1 of a component of an agent's state ([agents] dim)."),
    "input_component": ("input component index", "1",
                        "Index 0..m-1 of a component of an agent's input, where the input "
                        "matrices B_i are N x m with m < N."),
    "pair": ("estimation pair index", "1",
             "Index of an estimation pair (i, l): agent i's estimate of agent l, i in K_l, "
             "in the run's pair order (grouped by target)."),
    "recorded_agent": ("recorded agent label", "1",
                       "Labels of the agents whose full x and u the file records "
                       "([output] agents and max_bytes); the others have only their measures."),
    "recorded_pair": ("recorded estimation pair index", "1",
                      "Index along the run's pairs of each pair whose estimates xhat and uhat "
                      "the file records: every estimate of each recorded agent."),
    "estimator": ("estimating agent", "1",
                  "Label of the agent i that keeps the pair's estimate (its observer)."),
    "target": ("estimated agent", "1",
               "Label of the agent l whose state and input the pair estimates."),
    "group": ("agent model group", "1",
              "Name of the model (group of the scenario's team) each agent of a mixed team "
              "follows."),
    # ---- the series
    "x": ("agent state", "1", f"State x_i of each agent at each sample, {_STATE_UNITS}."),
    "u": ("agent control input", "1",
          f"Control input u_i of each agent at each sample, {_INPUT_UNITS}."),
    "xhat": ("state estimate", "1",
             f"Estimate xhat^i_l of target l's state kept by the pair's estimator i (the "
             f"k-hop state observer), {_STATE_UNITS}."),
    "uhat": ("input estimate", "1",
             f"Estimate uhat^i_l of target l's input kept by the pair's estimator i (the "
             f"input observer), {_INPUT_UNITS}."),
    "state_error": ("state estimation error norm", "1",
                    f"||x~_l||, the Euclidean norm of xhat^i_l - x_l stacked over every "
                    f"estimator i in K_l, {_STATE_UNITS}; 0 for an agent nobody "
                    "estimates."),
    "input_error": ("input estimation error norm", "1",
                    f"||u~_l||, the Euclidean norm of uhat^i_l - u_l stacked over every "
                    f"estimator i in K_l, {_INPUT_UNITS}."),
    "objective_error": ("objective error", "1",
                        "Distance of the team from the controller's goal: the largest distance "
                        "of an agent from the agents' mean after the formation offsets "
                        f"(flocking adds the velocities' spread), {_STATE_UNITS}."),
    "state_scale": ("largest state magnitude", "1",
                    f"max |x| over every agent and component, {_STATE_UNITS}."),
    "input_scale": ("largest input magnitude", "1",
                    f"max |u| over every agent and component, {_INPUT_UNITS}."),
    # ---- the design, per estimated agent l (0 gain, NaN bound: nobody estimates l)
    "omega": ("state observer gain omega", "1",
              "omega_l, the gain of the state observer's linear innovation term "
              "omega_l G xi (the paper's Lemma 3), per estimated agent l; 0 where nobody "
              "estimates l."),
    "theta": ("state observer gain theta", "1",
              "theta_l, the gain of the state observer's sign term theta_l sign(G xi) "
              "(Theorem 1), per estimated agent l, in state units per second."),
    "pi": ("input observer gain pi", "1",
           "pi_l, the gain of the input observer's sign term (Theorem 2), per estimated "
           "agent l, in input units per second."),
    "omega_min": ("lower bound of omega", "1",
                  "Lemma 3's lower bound (25) on omega_l; NaN where nobody estimates l."),
    "theta_min": ("lower bound of theta", "1",
                  "Theorem 1's bound (34) that theta_l must lie strictly above; NaN where "
                  "nobody estimates l."),
    "pi_min": ("lower bound of pi", "1",
               "Theorem 2's bound that pi_l must lie strictly above; NaN where nobody "
               "estimates l."),
    # ---- the run's end and its graphs, over every agent whatever [output] records
    "x_final": ("final agent state", "1",
                "Every agent's state x_i at the last recorded sample, whatever the file "
                "records of x (its time, s, is the attribute time; NaN before any sample); "
                f"for an interrupted run (complete = 0) its last recorded sample, {_STATE_UNITS}."),
    "comm_edge_source": ("communication edge source agent", "1",
                         "One end of each undirected edge of the communication graph (the "
                         f"1-hop links the observers exchange over), {_EDGE}."),
    "comm_edge_target": ("communication edge target agent", "1",
                         f"The other end of each communication edge, {_EDGE}."),
    "task_edge_source": ("task edge source agent", "1",
                         f"{_TASK}One end of each task edge of the controller, {_EDGE}."),
    "task_edge_target": ("task edge target agent", "1",
                         f"{_TASK}The other end of each task edge, {_EDGE}."),
}  # fmt: skip

#: Coordinates with a CF axis (the others have none that fits).  The time is simulated
#: seconds from the run's start: CF's time coordinate wants "seconds since <epoch>", which
#: a simulation has not (and xarray would decode it to dates), so no standard_name "time".
_STANDARD = {"time": {"axis": "T"}}


def variable_attrs(name: str) -> dict:
    """The CF attributes of variable ``name``: long_name, units, description and, for
    the time, its axis.

    Raises
    ------
    KeyError
        For a variable :data:`VARIABLES` does not describe: a new variable
        of the file must be described there first.
    """
    long_name, units, description = VARIABLES[name]
    return {"long_name": long_name, "units": units, "description": description,
            **_STANDARD.get(name, {})}  # fmt: skip


def global_attrs(version: str) -> dict:
    """The CF global attributes of a results file written by khop ``version``.

    ``history`` names the writer without a date, so that a run's file is the
    same whichever way it was written (streamed, or from ``to_xarray``).
    """
    return {
        "Conventions": CONVENTIONS,
        "source": f"khop {version}: multi-agent systems with k-hop distributed observers",
        "references": REFERENCES,
        "history": f"written by khop {version}",
    }


def describe(ds, final_time: float) -> None:
    """Give every variable of the ``xarray.Dataset`` ``ds`` its CF attributes, in place.

    ``final_time`` is ``x_final``'s ``time`` attribute (s): the last recorded
    sample's time, NaN before any.
    """
    for name, var in ds.variables.items():
        var.attrs.update(variable_attrs(name))
    ds["x_final"].attrs["time"] = final_time
