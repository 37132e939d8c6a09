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
from khop.scenario.schema import MODEL_NAMES, AgentsSpec, ControllerSpec, FlockingGain

__all__ = ["check_group_names", "check_team", "group_names"]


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
    owner: dict = {}
    for name, group in zip(names, agents.group or (), strict=True):
        where = f"[[agents.group]] {name!r}"
        if not group.agents:
            raise KhopInputError(f"{where} names no agent")
        for lab in group.agents:
            if lab in owner:
                other = owner[lab]
                raise KhopInputError(
                    f"agent {lab!r} is in two groups, {other!r} and {name!r}; an agent has one "
                    "model"
                    if other != name
                    else f"{where} names agent {lab!r} twice"
                )
            owner[lab] = name
            if labels is not None and lab not in labels:
                near = closest(str(lab), map(str, labels))
                raise KhopInputError(f"{where}: {lab!r} is not an agent of [network]{near}")
        model = group.model if group.model is not None else agents.model_name
        A = group.A if group.A is not None else (agents.A if group.model is None else None)
        _check_model(model, A, group.B if group.B is not None else agents.B, where, dim, widths)
    if labels is not None and agents.group and agents.model is None:
        missing = [lab for lab in labels if lab not in owner]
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
        _rows(A, (dim, dim), f"{where} A", f"a {dim} x {dim} matrix for dim = {dim}")
    elif model == "linear":
        raise KhopInputError(f"{where} A is required for model = 'linear'; give an N x N matrix")
    if B is not None:
        width = len(B[0]) if len(B) else 0
        _rows(B, (dim, width), f"{where} B", f"an N x m matrix, {dim} rows for dim = {dim}")
        if not 1 <= width <= dim:
            raise KhopInputError(
                f"{where} B has {width} columns; an input matrix is N x m with 1 <= m <= N = {dim}"
            )
        widths[where] = width
    elif not top:
        widths[where] = dim


def _rows(rows, shape: tuple[int, int], where: str, what: str) -> None:
    widths = {len(r) for r in rows}
    if len(widths) > 1:
        raise KhopInputError(f"{where} is ragged (rows of {sorted(widths)} numbers): {what}")
    got = (len(rows), widths.pop() if widths else 0)
    if got != shape:
        raise KhopInputError(f"{where} has shape {got}, expected {shape}: {what}")


def _check_controller(agents: AgentsSpec, ctrl: ControllerSpec, names: tuple[str, ...]) -> None:
    models = {agents.model_name} | {g.model for g in agents.group or () if g.model is not None}
    if ctrl.type == "flocking" and not agents.group and agents.model_name != "double_integrator":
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
    for key in ("feedback", "damping"):
        table = getattr(ctrl, key)
        if isinstance(table, dict):
            check_group_names(key, table, names)


def check_group_names(where: str, table, names) -> None:
    """A ``[controller]`` table ``{group = matrix}`` names only groups of the team."""
    unknown = [name for name in table if name not in names]
    if unknown:
        raise KhopInputError(
            f"[controller] {where} names unknown group {unknown[0]!r}; groups are "
            f"{list(names)!r}"
        )
