"""What a modelled channel costs a run: ratios to the perfect channel on the same machine.

For generated random-geometric teams (mean degree 8, the largest component,
k = 3, N = 2, consensus on partners 2 and 3 hops away) of ``--sizes`` agents,
it times a forward-Euler run of ``--steps`` steps with the perfect channel
(today's path: the fused kernel from 20,000 pairs on, numpy below) and with
each modelled channel below, and prints each one's median time per step and
its ratio to the perfect one:

* a fixed relay delay of 5 steps (one gather from a ring per message kind);
* every hop delayed 5 steps (the relayed values 10);
* relay delays drawn per message from 0..5 steps (the window scan);
* loss 0.2 (hold the last value);
* noise on relayed states.

The runs take turns within each of ``--repeats`` repeats, so that load from
other processes falls on all alike; medians over the repeats.

Usage::

    python benchmarks/channel.py [--sizes 200 2000 20000] [--steps 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from teams import team_scenario  # noqa: E402

import khop  # noqa: E402
from khop.engines.local import integrate  # noqa: E402

CHANNELS = {
    "perfect": {},
    "relay 5 steps": {"relay_delay": 0.005},
    "every hop 5 steps": {"relay_delay": 0.005, "estimate_delay": 0.005, "state_delay": 0.005},
    "relay uniform 0..5": {"relay_delay": {"uniform": [0.0, 0.005]}},
    "loss 0.2": {"loss": 0.2},
    "noise 1e-3": {"noise": 1e-3},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 2000, 20000])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    T = args.steps * 1e-3
    for n in args.sizes:
        base = khop.parse_scenario(team_scenario("channel-bench", n, T, mean_degree=8, seed=3))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            systems = {
                name: khop.build_system(base.replace(communication=comm))
                for name, comm in CHANNELS.items()
            }
        pairs = systems["perfect"].structure.n_pairs
        times: dict[str, list[float]] = {name: [] for name in CHANNELS}
        for repeat in range(args.repeats + 1):  # the first is a warm-up (JIT, caches)
            for name, system in systems.items():
                start = time.perf_counter()
                integrate(system.loop, system.initial_state(), T, 1e-3, record_every=args.steps)
                if repeat:
                    times[name].append((time.perf_counter() - start) / args.steps)
        perfect = statistics.median(times["perfect"])
        print(f"n = {systems['perfect'].network.n} agents, {pairs} pairs, {args.steps} steps")
        for name in CHANNELS:
            median = statistics.median(times[name])
            print(f"  {name:<20} {median * 1e3:8.3f} ms/step  {median / perfect:6.2f} x perfect")


if __name__ == "__main__":
    main()
