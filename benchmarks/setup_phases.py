"""The set-up's phases on one process, and a bit-for-bit check against another tree.

Builds the scale benchmark's scenario (``benchmarks/scale.py``:
``scenario_text(n, T=1e-3)``, a random geometric graph of mean degree 8, k = 3,
generated task partners 2 and 3 hops away) at each ``--sizes`` n, each in
its own process (after a 200-agent build there has paid for the imports),
and prints each phase's wall seconds (``System.setup_seconds``) and CPU
seconds (on a shared machine the wall times count the neighbours' load too),
the totals and the process's peak resident memory (``VmHWM``).

``--compare REVDIR`` (another tree's ``src``, e.g. a ``git worktree``'s)
builds every size and every example scenario (``examples/*.toml`` and the
built-in ones) once with that tree's code and once with this one's, each in
its own process, saves every array of the built :class:`khop.System` to an
``.npz`` in ``--scratch`` (the structure, the terms, the controller and its
sum layouts, the design, the loop's gains: whatever dataclass fields hold,
found by walking them; arrays over :data:`DIGEST_ABOVE` elements as their
SHA-256) and checks that both trees give the same arrays: the same names,
dtypes, shapes and bytes (so NaNs and signed zeros count);
the plant's step bound, which ARPACK computes from a random start vector
(two runs of the same code differ in its last bits), to a relative 1e-12.
It exits 1 if any build differs.

Usage::

    python benchmarks/setup_phases.py --sizes 100000 1000000
    python benchmarks/setup_phases.py --sizes 10000 100000 --compare /tmp/wt-setup/src
    python benchmarks/setup_phases.py --sizes 100000 --src /tmp/wt-setup/src   # time the old
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: Fields that hold no array of the build (the scenario, messages, timings) are not walked.
_SKIPPED_FIELDS = {"scenario", "warnings", "setup_seconds"}
#: Arrays of more elements are saved as their SHA-256 digest (with dtype and shape).
DIGEST_ABOVE = 2**22


def arrays_of(obj, prefix: str, out: dict, seen: set) -> dict:
    """Every array reachable from ``obj`` through dataclass fields, tuples and dicts.

    Sparse matrices give ``data``, ``indices``, ``indptr`` and ``shape``; numbers
    become 0-d arrays, so a changed float counts too.  ``out`` maps a dotted
    path to its array.
    """
    import scipy.sparse as sp

    plain_callable = callable(obj) and not dataclasses.is_dataclass(obj)  # a model's drift
    if obj is None or isinstance(obj, (str, bytes, type)) or plain_callable:
        return out
    if isinstance(obj, np.ndarray):
        if obj.dtype != object:
            out[prefix] = obj
        return out
    if isinstance(obj, (bool, int, float, complex, np.number, np.bool_)):
        out[prefix] = np.asarray(obj)
        return out
    if id(obj) in seen:  # shared parts (the structure in the loop) once
        return out
    seen.add(id(obj))
    if sp.issparse(obj):
        csr = obj.tocsr() if obj.format not in ("csr", "csc") else obj
        for name in ("data", "indices", "indptr"):
            out[f"{prefix}.{name}"] = getattr(csr, name)
        out[f"{prefix}.shape"] = np.asarray(csr.shape)
        return out
    if dataclasses.is_dataclass(obj):
        names = [f.name for f in dataclasses.fields(obj)]
        for name in names:
            if name not in _SKIPPED_FIELDS:
                arrays_of(getattr(obj, name), f"{prefix}.{name}", out, seen)
        return out
    if isinstance(obj, (tuple, list)):
        if obj and all(isinstance(v, (bool, int, float, str, np.number)) for v in obj):
            out[prefix] = np.asarray([str(v) for v in obj] if _mixed(obj) else list(obj))
            return out  # one array for labels, bounds and such, not one per item
        for i, item in enumerate(obj):
            arrays_of(item, f"{prefix}[{i}]", out, seen)
        return out
    if isinstance(obj, dict):
        for key, item in obj.items():
            arrays_of(item, f"{prefix}[{key!r}]", out, seen)
        return out
    slots = getattr(type(obj), "__slots__", ())
    for name in (slots,) if isinstance(slots, str) else slots:  # plain slotted classes
        if hasattr(obj, name) and name not in _SKIPPED_FIELDS:
            arrays_of(getattr(obj, name), f"{prefix}.{name}", out, seen)
    return out


def _mixed(items) -> bool:
    """Whether a tuple of scalars mixes text and numbers (then it is saved as text)."""
    return len({isinstance(v, str) for v in items}) > 1


def peak_mib() -> float:
    """This process's peak resident memory, MiB.

    ``VmHWM`` of ``/proc/self/status``: ``getrusage``'s ``ru_maxrss`` would
    carry the parent's peak over ``fork`` and ``exec``.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def scenario_of(what: str):
    """The scenario a child builds: a size (the scale scenario), a file, or a built-in name."""
    import khop

    if what.isdigit():
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from scale import scenario_text

        # Ten steps: the build does not depend on [simulation], but the memory check
        # before it counts the recorded samples, which T = 1 would take past 16 GB.
        return khop.parse_scenario(scenario_text(int(what), T=1e-3))
    if what.endswith(".toml"):
        return khop.load_scenario(what)
    return khop.builtin_scenario(what)


def child(what: str, save: str | None) -> dict:
    """Build one scenario in this process: its phases, wall time, peak memory; save its arrays.

    Each phase's CPU seconds too (``time.process_time`` at each phase's start):
    on a shared machine the wall times count the neighbours' load as well.
    """
    import khop

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        if what.isdigit():  # imports and first calls are the process's, not the size's
            khop.build_system(scenario_of("200"))
        scenario = scenario_of(what)
        marks = []
        start, cpu = time.perf_counter(), time.process_time()
        system = khop.build_system(scenario, phase=lambda name: marks.append(time.process_time()))
        wall, ends = time.perf_counter() - start, marks[1:] + [time.process_time()]
    peak = peak_mib()
    names = [name for name, _ in system.setup_seconds]
    result = {
        "what": what,
        "khop": str(Path(khop.__file__).resolve().parent),
        "n": system.network.n,
        "pairs": system.structure.n_pairs,
        "phases": dict(system.setup_seconds),
        "cpu": {name: b - a for name, a, b in zip(names, marks, ends, strict=True)},
        "wall_s": wall,
        "cpu_s": time.process_time() - cpu,
        "peak_mib": peak,
    }
    if save:
        arrays = arrays_of(system, "system", {}, set())
        result["arrays"] = len(arrays)
        # Large arrays by their SHA-256 (and dtype, shape): a 10^6 build is gigabytes.
        for name, array in list(arrays.items()):
            if array.size > DIGEST_ABOVE:
                digest = hashlib.sha256(np.ascontiguousarray(array).tobytes()).digest()
                arrays[name] = np.frombuffer(digest, np.uint8)
                arrays[f"{name}#kind"] = np.asarray(f"{array.dtype}{array.shape}")
        np.savez(save, **arrays)
    return result


def run_child(src: Path, what: str, save: Path | None) -> dict:
    """:func:`child` in a fresh interpreter whose ``khop`` is ``src``'s."""
    env = dict(os.environ, PYTHONPATH=str(src), MPLBACKEND="Agg")
    cmd = [sys.executable, __file__, "--child", what]
    if save is not None:
        cmd += ["--save", str(save)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"{what} with {src}: {done.stderr.strip()[-2000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if Path(result["khop"]) != src.resolve() / "khop":
        raise RuntimeError(f"the child imported khop from {result['khop']}, not {src}")
    return result


#: The plant's step bound comes from ARPACK's largest eigenvalue of the task
#: Laplacian, from a random start vector: two runs of the same code differ in the
#: last bits there.  Those arrays are held to this relative tolerance instead.
_ARPACK = ("_cache['spectrum']", "_cache['plant_dt_max']")
_ARPACK_RTOL = 1e-12


def differences(old: Path, new: Path) -> list[str]:
    """What differs between two saved builds: names, dtypes, shapes or bytes."""
    found = []
    with np.load(old) as a, np.load(new) as b:
        for name in sorted(set(a.files) ^ set(b.files)):
            found.append(f"{name}: only in {'old' if name in a.files else 'new'}")
        for name in sorted(set(a.files) & set(b.files)):
            x, y = a[name], b[name]
            if x.dtype != y.dtype or x.shape != y.shape:
                found.append(f"{name}: {x.dtype}{x.shape} -> {y.dtype}{y.shape}")
            elif any(tag in name for tag in _ARPACK) and x.tobytes() != y.tobytes():
                close = np.allclose(x, y, rtol=_ARPACK_RTOL, atol=0)
                found.append(f"{name}: {'within' if close else 'beyond'} ARPACK's noise")
            elif x.tobytes() != y.tobytes() and f"{name}#kind" in a.files:
                found.append(f"{name}: bytes differ (by their SHA-256)")
            elif x.tobytes() != y.tobytes():
                flat = (x.reshape(-1).view(np.uint8) != y.reshape(-1).view(np.uint8)).nonzero()
                where = flat[0][0] // max(1, x.itemsize)
                found.append(f"{name}: bytes differ (first at flat index {where})")
    return found


def report(r: dict) -> None:
    phases = ", ".join(f"{k} {v:.2f}" for k, v in r["phases"].items())
    cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu"].items())
    print(
        f"{r['what']:>12}  n {r['n']:>9,}  pairs {r['pairs']:>11,}  set-up {r['wall_s']:7.2f} s"
        f" (CPU {r['cpu_s']:.2f} s)  peak {r['peak_mib']:8,.0f} MiB\n{'':>14}wall: {phases}"
        f"\n{'':>14}CPU:  {cpu}",
        flush=True,
    )


def examples() -> list[str]:
    """Every example scenario: the files in ``examples/`` and the built-in ones."""
    files = sorted(str(p) for p in (ROOT / "examples").glob("*.toml"))
    builtin = (ROOT / "src" / "khop" / "scenario" / "examples").glob("*.toml")
    return files + sorted(p.stem for p in builtin)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[100_000])
    parser.add_argument("--src", type=Path, default=ROOT / "src", help="the tree to time")
    parser.add_argument("--compare", type=Path, metavar="REVDIR", help="another tree's src")
    parser.add_argument("--no-examples", action="store_true", help="compare the sizes only")
    parser.add_argument("--scratch", type=Path, default=Path("/tmp/khop-setup-compare"))
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--save", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.save)))
        return
    if args.compare is None:
        for n in args.sizes:
            report(run_child(args.src, str(n), None))
        return
    args.scratch.mkdir(parents=True, exist_ok=True)
    todo = [str(n) for n in args.sizes] + ([] if args.no_examples else examples())
    failed = 0
    for what in todo:
        tag = Path(what).stem if not what.isdigit() else what
        saved = {}
        for side, src in (("old", args.compare), ("new", args.src)):
            saved[side] = args.scratch / f"{tag}-{side}.npz"
            result = run_child(src, what, saved[side])
            print(f"[{side}]", end=" ")
            report(result)
        found = differences(saved["old"], saved["new"])
        noise = [line for line in found if line.endswith("within ARPACK's noise")]
        found = [line for line in found if line not in noise]
        failed += bool(found)
        verdict = "bit for bit equal" if not found else f"{len(found)} DIFFER"
        if noise:
            verdict += f" but {len(noise)} of the plant bound's, to ARPACK's noise (1e-12)"
        print(f"{tag}: {result['arrays']} arrays, {verdict}", flush=True)
        for line in found[:20]:
            print("   ", line)
        for path in saved.values():
            path.unlink()
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
