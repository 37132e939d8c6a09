"""The checks of ``[agents]`` models and groups, and of the controller's gains per group.

Shapes and names only (no numerics): each model's name, ``A`` against
``dim``, ``B`` as ``dim x m`` with one ``m`` for the whole team, every agent
in at most one group and, without a top-level model, in exactly one.  That
``B`` has full column rank is checked where it is built
(:func:`khop.control.dynamics.input_matrix`), the group's agents against the
graph's labels once the graph exists when it is generated.
"""

from __future__ import annotations

from khop.errors import KhopInputError, closest
from khop.scenario.messages import check_shape
from khop.scenario.schema import MODEL_NAMES, AgentsSpec, ControllerSpec, FlockingGain

__all__ = ["REST", "check_group_names", "check_team", "group_names", "second_order_law"]

#: The group of the agents in no ``[[agents.group]]`` (they take ``[agents] model``).
REST = "rest"


def second_order_law(kind: str, gain) -> bool:
    """Whether the controller runs the second-order law on ``x = [p, v]``: flocking, or a
    formation whose ``gain`` is a table ``{position, velocity, damping}``."""
    table = gain is not None and not isinstance(gain, (int, float))
    return kind == "flocking" or (kind == "formation" and table)


def group_names(agents: AgentsSpec) -> tuple[str, ...]:
    """Each group's name: as given, else ``group 1``, ``group 2``, ... (in file order)."""
    return tuple(
        g.name if g.name is not None else f"group {i + 1}" for i, g in enumerate(agents.group or ())
    )


def check_team(agents: AgentsSpec, ctrl: ControllerSpec, labels: tuple | None) -> None:
    """``[agents]`` models and groups, and ``[controller]`` gains that depend on them.

    Parameters
    ----------
    labels : tuple or None
        The graph's agents when the file lists them, None for a generated graph.
    """
    dim = agents.dim
    widths: dict[str, int] = {}
    _check_model(agents.model, agents.A, agents.B, "[agents]", dim, widths, top=True)
    names = group_names(agents)
    if len(set(names)) < len(names):
        twice = next(name for name in names if names.count(name) > 1)
        raise KhopInputError(f"[[agents.group]] name {twice!r} is given to two groups")
    if REST in names and agents.model is not None:
        raise KhopInputError(
            f"[[agents.group]] name {REST!r} is the group of the agents in no group (they take "
            "[agents] model); choose another name"
        )
    owner: dict = {}  # by the label as text: 1 and "1" are one agent once written
    for name, group in zip(names, agents.group or (), strict=True):
        where = f"[[agents.group]] {name!r}"
        if not group.agents:
            raise KhopInputError(f"{where} names no agent")
        for lab in group.agents:
            if str(lab) in owner:
                other = owner[str(lab)]
                raise KhopInputError(
                    f"agent {lab!r} is in two groups, {other!r} and {name!r}; an agent has one "
                    "model"
                    if other != name
                    else f"{where} names agent {lab!r} twice"
                )
            owner[str(lab)] = name
            if labels is not None and lab not in labels:
                near = closest(str(lab), map(str, labels))
                raise KhopInputError(f"{where}: {lab!r} is not an agent of [network]{near}")
        model = group.model if group.model is not None else agents.model_name
        A = group.A if group.A is not None else (agents.A if group.model is None else None)
        _check_model(model, A, group.B if group.B is not None else agents.B, where, dim, widths)
    if labels is not None and agents.group and agents.model is None:
        missing = [lab for lab in labels if str(lab) not in owner]
        if missing:
            raise KhopInputError(
                f"agent {missing[0]!r} is in no [[agents.group]] and [agents] gives no model "
                "for the rest; add it to a group or set [agents] model"
            )
    if len(set(widths.values())) > 1:
        listed = ", ".join(f"{where} m = {m}" for where, m in widths.items())
        raise KhopInputError(
            f"the input matrices differ in width ({listed}); every agent needs the same m"
        )
    _check_controller(agents, ctrl, names)


def _check_model(model, A, B, where: str, dim: int, widths: dict, *, top: bool = False) -> None:
    if model is not None and model not in MODEL_NAMES:
        raise KhopInputError(
            f"{where} model = {model!r}{closest(model, MODEL_NAMES)}; valid: "
            f"{', '.join(MODEL_NAMES)}"
        )
    if A is not None:
        check_shape(A, (dim, dim), f"{where} A", f"a {dim} x {dim} matrix for dim = {dim}")
    elif model == "linear":
        raise KhopInputError(f"{where} A is required for model = 'linear'; give an N x N matrix")
    if B is not None:
        width = len(B[0]) if len(B) else 0
        if not 1 <= width <= dim:
            raise KhopInputError(
                f"{where} B has {width} columns; an input matrix is N x m with 1 <= m <= N = {dim}"
            )
        check_shape(B, (dim, width), f"{where} B", f"an N x m matrix, {dim} rows for dim = {dim}")
        widths[where] = width
    elif not top:
        widths[where] = dim


def _check_controller(agents: AgentsSpec, ctrl: ControllerSpec, names: tuple[str, ...]) -> None:
    models = {agents.model_name} | {g.model for g in agents.group or () if g.model is not None}
    # The classic case by name; a team's models (A, B) are checked once built (make_controller).
    classic = not agents.group and agents.B is None
    if ctrl.type == "flocking" and classic and agents.model_name != "double_integrator":
        raise KhopInputError(
            "[controller] type = 'flocking' needs [agents] model = 'double_integrator' "
            f"(x = [position, velocity]), got {agents.model_name!r}"
        )
    if ctrl.type == "flocking" and agents.dim % 2:
        raise KhopInputError(
            f"[controller] type = 'flocking' needs positions then velocities, an even dim; "
            f"got dim = {agents.dim} (models {', '.join(sorted(models))})"
        )
    if isinstance(ctrl.gain, FlockingGain) and ctrl.type not in ("flocking", "formation"):
        raise KhopInputError(
            "[controller] gain is a table, which flocking and a second-order formation take; "
            "give one number > 0"
        )
    if isinstance(ctrl.gain, float) and not ctrl.gain > 0:
        raise KhopInputError(
            f"[controller] gain = {ctrl.gain!r} is not a positive number; it must be > 0"
        )
    if ctrl.type == "linear":
        if ctrl.feedback is None:
            raise KhopInputError(
                "[controller] type = 'linear' needs feedback = K (m x N), or a table "
                "{group = K} with one matrix per [[agents.group]]"
            )
        if ctrl.gain is not None:
            raise KhopInputError(
                "[controller] gain is set for type = 'linear', whose gains are feedback and damping"
            )
    else:
        for key in ("feedback", "damping"):
            if getattr(ctrl, key) is not None:
                raise KhopInputError(
                    f"[controller] {key} is for type = 'linear'; type = {ctrl.type!r} takes gain"
                )
    # The agents in no group form the group "rest" when a top-level model is given.
    known = (*names, REST) if agents.group and agents.model is not None else names
    for key in ("feedback", "damping"):
        table = getattr(ctrl, key)
        if isinstance(table, dict):
            check_group_names(key, table, known)


def check_group_names(where: str, table, names) -> None:
    """A ``[controller]`` table ``{group = matrix}`` names only groups of the team."""
    unknown = [name for name in table if name not in names]
    if unknown:
        raise KhopInputError(
            f"[controller] {where} names unknown group {unknown[0]!r}; groups are "
            f"{list(names)!r}"
        )
