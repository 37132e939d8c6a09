"""The ``khop agent`` and ``khop deploy`` commands: what they do.

Their options are :mod:`khop.cli.parser`'s.  Nothing here imports numpy or
Zenoh until a command runs.
"""

from __future__ import annotations

import sys
import zlib
from pathlib import Path

from khop.cli.hooks import CliHooks
from khop.errors import KhopInputError

__all__ = ["agent_command", "deploy_command"]

#: Exit status of a deployment that lost an agent and stopped, or whose agent failed.
EXIT_DEPLOY_FAILED = 1


def _options(args, scenario):
    """The scenario's ``[deploy]`` settings, overridden by the command line."""
    spec = scenario.deploy
    mode = args.mode or spec.mode
    timeout = spec.timeout if args.timeout is None else args.timeout
    if not timeout > 0:
        raise KhopInputError(f"--timeout {args.timeout} is not a positive number of seconds")
    return mode, float(timeout), args.on_loss or spec.on_loss


def agent_command(args, hooks: CliHooks) -> int:
    """``khop agent``: one agent of the scenario, until the run ends."""
    from khop.engines.deploy.node import NodeOptions, main_entry, require_zenoh
    from khop.engines.deploy.plan import read_plan

    require_zenoh()
    scenario = hooks.load(args.scenario)
    mode, timeout, on_loss = _options(args, scenario)
    if args.plan is not None:  # the launcher built every plan once
        plan = read_plan(args.plan)
        if str(plan.label) != args.id:
            raise KhopInputError(f"--plan {args.plan} is agent {plan.label!r}, not {args.id!r}")
    else:
        from khop.engines.deploy.engine import check_per_agent
        from khop.engines.deploy.plan import agent_plans
        from khop.results.trajectory import check_run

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
        plan = agent_plans(system, [labels.index(args.id)])[0]
    run = _run_id(args.run, scenario)
    parts = args.parts or Path("results") / scenario.name / "agents"
    parts.mkdir(parents=True, exist_ok=True)
    options = NodeOptions(run=run, listen=(args.listen,), connect=tuple(args.connect),
                          mode=mode, timeout=timeout, start_timeout=args.start_timeout,
                          on_loss=on_loss)  # fmt: skip
    return main_entry(plan, options, parts)


def _run_id(text: str | None, scenario) -> int:
    if text is None:
        return zlib.crc32(scenario.text.encode())
    try:
        value = int(text, 16)
    except ValueError:
        raise KhopInputError(f"--run {text!r} is not a hexadecimal run id") from None
    if not 0 <= value < 2**32:
        raise KhopInputError(f"--run {text!r} does not fit in 32 bits")
    return value


def deploy_command(args, hooks: CliHooks) -> int:
    """``khop deploy``: launch, merge, write the folder; exit 1 if an agent was lost and the
    run stopped, or an agent failed."""
    from khop.engines.deploy.launcher import DeployEngine, DeployOptions
    from khop.engines.deploy.node import require_zenoh
    from khop.engines.run import run_to_folder
    from khop.results.folder import complete_in

    scenario = hooks.load(args.scenario)
    mode, timeout, on_loss = _options(args, scenario)
    require_zenoh()
    system = hooks.build(scenario)
    out = hooks.output_folder(scenario)
    quiet = args.quiet or args.json

    def on_event(ev: dict) -> None:
        if ev.get("event") == "lost" and not args.json:
            labels = system.network.labels
            print(f"khop: agent {labels[ev['neighbour']]!r} is silent: noticed by "
                  f"{labels[ev['agent']]!r} at round {ev['round']} after {ev['silent']:g} s",
                  file=sys.stderr, flush=True)  # fmt: skip

    engine = DeployEngine(
        args.scenario or "paper", DeployOptions(mode, timeout, on_loss), on_event=on_event
    )
    with hooks.progress(f"{scenario.name} ({system.network.n} agents, {mode})") as progress:
        result, written = run_to_folder(
            system, out, progress=progress, figures=not args.no_figures, engine=engine
        )
    with complete_in(out):
        summary = result.summary()
        status = hooks.finish(summary, written)
    info = summary["engine"]
    if not quiet:
        print(deploy_line(info))
    if info["outcome"] in ("lost", "failed"):
        print(f"khop: deploy stopped: {stop_reason(info)}; wrote {out} (complete = 0)",
              file=sys.stderr)  # fmt: skip
        return EXIT_DEPLOY_FAILED
    return status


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
