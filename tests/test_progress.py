"""Set-up progress: the phases build_system names, their timings, and the status line."""

from __future__ import annotations

import io
import sys
import time

import khop
from khop.cli import terminal
from khop.cli.main import main

PHASES = [
    "network",
    "k-hop sets",
    "innovation terms",
    "spectra of M_l",
    "controller",
    "observer design",
    "plant step bound",
]


def test_build_system_names_each_phase_once_in_order_and_times_it():
    seen: list[str] = []
    start = time.perf_counter()
    system = khop.build_system(khop.builtin_scenario(), phase=seen.append)
    elapsed = time.perf_counter() - start
    assert seen == PHASES
    assert [name for name, _ in system.setup_seconds] == PHASES
    seconds = [s for _, s in system.setup_seconds]
    assert all(s >= 0 for s in seconds) and sum(seconds) <= elapsed


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_status_line_shows_the_current_phase(monkeypatch):
    err = _Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(terminal, "PROGRESS_AFTER_S", 0.0)
    with terminal.SetupProgress(enabled=True, label="demo") as phase:
        deadline = time.monotonic() + 5
        while phase.status is None and time.monotonic() < deadline:
            time.sleep(0.01)
        phase("spectra of M_l")
        time.sleep(0.3)  # a refresh or two
    assert phase.status is not None
    assert "setting up demo: spectra of M_l" in err.getvalue()


def test_no_status_line_when_disabled_or_quick(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stderr", _Terminal())
    with terminal.SetupProgress(enabled=False, label="demo") as phase:
        phase("network")
        time.sleep(0.05)
    assert phase.status is None
    # The paper scenario sets up in milliseconds: below the threshold, nothing shows.
    assert main(["design", "--json"]) == 0
    assert "setting up" not in sys.stderr.getvalue()
    assert "setting up" not in capsys.readouterr().err


def test_the_plant_bound_is_computed_once_per_build(monkeypatch):
    """build_system computes it (to refuse an unstable loop); the run's checks reuse it."""
    import khop.system

    calls = []
    real = khop.system.plant_dt_max
    monkeypatch.setattr(
        khop.system, "plant_dt_max", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    system = khop.build_system(khop.builtin_scenario())
    system.check_step()
    system.plant_dt_max()
    assert len(calls) == 1
