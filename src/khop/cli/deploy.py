"""The ``khop agent``, ``khop plan``, ``khop merge`` and ``khop deploy`` commands.

Their options are :mod:`khop.cli.parser`'s.  Nothing here imports numpy or
Zenoh until a command runs; ``khop agent PLAN`` reads its plan file and
nothing else (no scenario, no system), so it starts alike for any team size.
"""

from __future__ import annotations

import re
import sys
import zlib
from pathlib import Path

from khop.cli.hooks import CliHooks
from khop.errors import KhopInputError

__all__ = ["agent_command", "deploy_command", "merge_command", "plan_command"]

#: Exit status of a deployment that lost an agent and stopped, or whose agent failed.
EXIT_DEPLOY_FAILED = 1


def _options(args, scenario):
    """The scenario's ``[deploy]`` settings, overridden by the command line."""
    spec = scenario.deploy
    mode = args.mode or spec.mode
    timeout = _timeout(args, spec.timeout, "[deploy] timeout")
    return mode, timeout, args.on_loss or spec.on_loss


def _timeout(args, default: float, where: str) -> float:
    """``--timeout``, else ``default`` (named ``where``): a positive number of seconds."""
    timeout = default if args.timeout is None else args.timeout
    if not timeout > 0:
        given = f"--timeout {args.timeout}" if args.timeout is not None else f"{where} {timeout}"
        raise KhopInputError(f"{given} is not a positive number of seconds")
    return float(timeout)


def agent_command(args, hooks: CliHooks) -> int:
    """``khop agent``: one agent, from its plan file (or ``--id`` of a scenario), to the end."""
    from khop.engines.deploy.node import require_zenoh

    require_zenoh()
    if args.id is not None:
        return _start(_scenario_plan(args, hooks), args)
    if args.scenario is None:
        raise KhopInputError(
            "khop agent needs the agent's plan file (khop plan SCENARIO --out DIR writes them), "
            "or --id LABEL to start an agent of a scenario"
        )
    from khop.engines.deploy.plan_file import read_plan_file

    return _start(read_plan_file(args.scenario), args)


def _scenario_plan(args, hooks: CliHooks):
    """Agent ``--id``'s plan, built here from the whole scenario: its plan set and key are
    derived from the scenario's text, the run id is its CRC-32, so that agents started from
    the same file agree."""
    from khop.engines.deploy.engine import check_per_agent
    from khop.engines.deploy.plan import agent_plans, scenario_keys
    from khop.engines.deploy.plan_file import PlanFile, RunParams
    from khop.results.trajectory import check_run

    scenario = hooks.load(args.scenario)
    _options(args, scenario)  # a bad --timeout is refused before the build
    system = hooks.build(scenario)
    check_per_agent(system, "khop agent")
    check_run(system)
    labels = [str(v) for v in system.network.labels]
    if args.id not in labels:
        from khop.errors import closest

        raise KhopInputError(
            f"--id {args.id!r} is not an agent of {scenario.source}"
            f"{closest(args.id, labels)}; agents are {', '.join(labels[:12])}"
            f"{', ...' if len(labels) > 12 else ''}"
        )
    # Agents started apart from one scenario must agree on a key without a plan set: the
    # scenario's text is all they share, so the key is only as secret as the file
    # (docs/deploy.md says so: across hosts, agents start from plan files).
    plan_set, secret = scenario_keys(scenario.text)
    plan = agent_plans(system, [labels.index(args.id)], plan_set=plan_set, secret=secret)[0]
    spec = scenario.deploy
    run = RunParams(zlib.crc32(scenario.text.encode()), spec.mode, spec.timeout, spec.on_loss,
                    scenario.name)  # fmt: skip
    names = system.network.labels
    return PlanFile(plan, run, neighbour_labels=tuple(names[int(j)] for j in plan.neighbours))


def _start(started, args) -> int:
    """Run the agent of ``started`` (a :class:`~khop.engines.deploy.plan_file.PlanFile`), the
    command line overriding its run's settings and endpoints."""
    from khop.engines.deploy.node import NodeOptions, main_entry

    r = started.run
    timeout = _timeout(args, r.timeout, "the plan's timeout")
    default = Path("results") / (re.sub(r"[^A-Za-z0-9._-]", "_", r.scenario).lstrip(".") or "_")
    parts = args.parts or default / "agents"
    try:
        parts.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise KhopInputError(f"cannot create the parts folder {parts}: {exc.strerror}") from None
    options = NodeOptions(
        run=r.run if args.run is None else _run_id(args.run),
        listen=(args.listen or started.listen or "tcp/127.0.0.1:0",),
        connect=tuple(started.connect if args.connect is None else args.connect),
        mode=args.mode or r.mode,
        timeout=float(timeout),
        start_timeout=args.start_timeout,
        on_loss=args.on_loss or r.on_loss,
    )
    return main_entry(started.plan, options, parts)


def _run_id(text: str) -> int:
    try:
        value = int(text, 16)
    except ValueError:
        raise KhopInputError(f"--run {text!r} is not a hexadecimal run id") from None
    if not 0 <= value < 2**32:
        raise KhopInputError(f"--run {text!r} does not fit in 32 bits")
    return value


def plan_command(args, hooks: CliHooks) -> int:
    """``khop plan``: every agent's plan file and the index, from one plan set."""
    from khop.engines.deploy.engine import check_per_agent
    from khop.engines.deploy.launcher import in_a_plan_set, write_plan_set
    from khop.engines.deploy.plan_file import RunParams
    from khop.results.folder import check_output_folder
    from khop.results.trajectory import check_run

    scenario = hooks.load(args.scenario)
    mode, timeout, on_loss = _options(args, scenario)
    check_output_folder(Path(args.out), owns=in_a_plan_set)  # before the build
    system = hooks.build(scenario)
    check_per_agent(system, "khop plan")
    check_run(system)
    run = RunParams(None, mode, timeout, on_loss, scenario.name)
    written = write_plan_set(system, args.out, run)
    if not args.quiet:
        print(f"wrote {len(written) - 1} plan files and {written['index']} "
              f"({scenario.name}, {mode}); start each with: khop agent PLAN --listen EP "
              "--connect EP...")  # fmt: skip
    return 0


def merge_command(args, hooks: CliHooks) -> int:
    """``khop merge``: the agents' parts into a results folder, as ``khop deploy`` writes."""
    from khop.engines.deploy.launcher import INDEX_FILE, MergeEngine, read_index
    from khop.scenario.spec import parse_scenario

    plans = args.plans
    if plans is None and (Path(args.parts) / INDEX_FILE).is_file():
        plans = Path(args.parts)
    index = read_index(plans) if plans is not None else None
    if args.scenario is not None:
        scenario = hooks.load(args.scenario)
    elif index is not None:
        text = index.get("scenario", {}).get("text")
        if not isinstance(text, str):
            raise KhopInputError(f"{Path(plans) / INDEX_FILE} holds no scenario; give --scenario")
        scenario = parse_scenario(text, source=f"{Path(plans) / INDEX_FILE}")
    else:
        raise KhopInputError(
            "khop merge needs the scenario the plans were made from: --scenario FILE, or "
            f"--plans DIR (the plan set's folder, holding {INDEX_FILE})"
        )
    spec = scenario.deploy
    run = index or {"mode": spec.mode, "timeout": spec.timeout, "on_loss": spec.on_loss}
    engine = MergeEngine(Path(args.parts), run["mode"], float(run["timeout"]), run["on_loss"],
                         plan_set=None if index is None else index.get("plan_set"))  # fmt: skip
    system = hooks.build(scenario)
    label = f"{scenario.name} (merge)"
    status, _ = _run_to_folder(args, hooks, system, engine, label, "the merged run")
    return status


def _run_to_folder(args, hooks: CliHooks, system, engine, label: str, what: str):
    """Run ``engine`` into the scenario's output folder, print the runtime's line, say why it
    stopped; ``(status, stopped)``, ``stopped`` when an agent was lost or failed."""
    from khop.engines.run import run_to_folder
    from khop.results.folder import complete_in

    out = hooks.output_folder(system.scenario)
    with hooks.progress(label) as progress:
        result, written = run_to_folder(
            system, out, progress=progress, figures=not args.no_figures, engine=engine
        )
    with complete_in(out):
        summary = result.summary()
        status = hooks.finish(summary, written)
    info = summary["engine"]
    if not (args.quiet or args.json):
        print(deploy_line(info))
    stopped = info["outcome"] in ("lost", "failed")
    if stopped:
        print(f"khop: {what} stopped: {stop_reason(info)}; wrote {out} (complete = 0)",
              file=sys.stderr)  # fmt: skip
    return status, stopped


def deploy_command(args, hooks: CliHooks) -> int:
    """``khop deploy``: launch, merge, write the folder; exit 1 if an agent was lost and the
    run stopped, or an agent failed."""
    from khop.engines.deploy.launcher import DeployEngine, DeployOptions
    from khop.engines.deploy.node import require_zenoh

    scenario = hooks.load(args.scenario)
    mode, timeout, on_loss = _options(args, scenario)
    require_zenoh()
    system = hooks.build(scenario)

    def on_event(ev: dict) -> None:
        if ev.get("event") == "lost" and not args.json:
            labels = system.network.labels
            print(f"khop: agent {labels[ev['neighbour']]!r} is silent: noticed by "
                  f"{labels[ev['agent']]!r} at round {ev['round']} after {ev['silent']:g} s",
                  file=sys.stderr, flush=True)  # fmt: skip

    engine = DeployEngine(
        args.scenario or "paper", DeployOptions(mode, timeout, on_loss), on_event=on_event
    )
    label = f"{scenario.name} ({system.network.n} agents, {mode})"
    status, stopped = _run_to_folder(args, hooks, system, engine, label, "deploy")
    return EXIT_DEPLOY_FAILED if stopped else status


def deploy_line(info: dict) -> str:
    """One line of the runtime's own measures."""
    wire, delay = info["wire"], info["link_delay_s"]
    per = wire["per_agent_per_round"]
    text = (
        f"deploy ({info['mode']}, {info['agents']} processes): "
        f"{info['rounds_per_second']:.0f} rounds/s, slowest agent {info['slowest_agent']!r}; "
        f"per agent per round {per['messages']['median']:.1f} messages, "
        f"{per['bytes']['median']:.0f} bytes (median); "
        f"link delay median {_ms(delay['median'])}, p99 {_ms(delay['p99'])}"
    )
    if info.get("message_age_s"):
        text += f"; message age median {_ms(info['message_age_s']['median'])}"
    if info["degraded"]:
        text += f"; DEGRADED: lost {', '.join(repr(e['agent']) for e in info['lost'])}"
    return text


def stop_reason(info: dict) -> str:
    if info["outcome"] == "failed":
        return info["failure"]
    e = info["lost"][0]
    return (
        f"agent {e['agent']!r} fell silent at round {e['round']} (noticed by "
        f"{', '.join(repr(v) for v in e['noticed_by'])} after {e['after']:g} s)"
    )


def _ms(seconds) -> str:
    return "n/a" if seconds is None else f"{1e3 * seconds:.2f} ms"
