"""``khop deploy`` of a generated team: rounds per second, bytes on the wire, link delays.

    python benchmarks/deploy.py [--agents 50] [--T 0.5] [--mode sync]

Writes a random-geometric scenario (mean degree 6, its largest component,
k = 3, consensus on partners 2 and 3 hops away), runs ``khop deploy`` on
it (one process per agent, Zenoh on 127.0.0.1) and prints what the
launcher measured: rounds per second, the slowest agent, messages and bytes
per agent per round beside ``8 x floats + 32 x messages``, and the link
delays.  One run on one machine: the figures move with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from teams import team_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=50)
    parser.add_argument("--T", type=float, default=0.5)
    parser.add_argument("--mode", choices=("sync", "async"), default="sync")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(team_scenario("deploy-bench", args.agents, args.T, mean_degree=6, seed=2))
        start = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "khop", "deploy", str(path), "--out", f"{tmp}/out",
             "--json", "--no-figures", "--mode", args.mode],
            capture_output=True, text=True,
        )  # fmt: skip
        wall = time.perf_counter() - start
        if done.returncode != 0:
            sys.exit(f"khop deploy failed ({done.returncode}): {done.stderr.strip()}")
        summary = json.loads(done.stdout)
    info = summary["engine"]
    wire = info["wire"]
    per = wire["per_agent_per_round"]
    delay = info["link_delay_s"]
    steps = summary["steps"]
    print(f"{info['agents']} agents, {args.mode}, {steps} rounds: {wall:.1f} s end to end")
    print(f"rounds per second: {info['rounds_per_second']:.0f} (slowest agent "
          f"{info['slowest_agent']!r})")  # fmt: skip
    print(f"per agent per round (min / median / max): messages "
          f"{per['messages']['min']:.1f} / {per['messages']['median']:.1f} / "
          f"{per['messages']['max']:.1f}; bytes {per['bytes']['min']:.0f} / "
          f"{per['bytes']['median']:.0f} / {per['bytes']['max']:.0f}; floats "
          f"{per['floats']['min']:.0f} / {per['floats']['median']:.0f} / "
          f"{per['floats']['max']:.0f}")  # fmt: skip
    print(f"bytes sent {wire['bytes_sent']:,} = 8 x {wire['floats_sent']:,} floats + 32 x "
          f"{wire['messages_sent']:,} messages: {wire['bytes_equal_8_floats_plus_headers']}; "
          f"heartbeats {wire['heartbeats']}, dropped {wire['dropped'] or 0}")  # fmt: skip
    print(f"link delay: median {1e3 * delay['median']:.2f} ms, p99 {1e3 * delay['p99']:.2f} ms, "
          f"max {1e3 * delay['max']:.1f} ms over {delay['count']:,} messages")  # fmt: skip


if __name__ == "__main__":
    main()
