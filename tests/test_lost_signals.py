"""A Ctrl-C that the code it lands in swallows is raised again; one seen is not.

CPython runs a signal's handler between two bytecodes of whatever runs, and
an exception raised inside Python code that C code called and then cleared
the error of (an attribute lookup, an import's ``hasattr``) never unwinds:
the user's Ctrl-C would be lost.  The command line notes each signal its
handlers raise on (:func:`khop.errors.signalled`) and its progress
callbacks raise it again (:func:`khop.errors.raise_lost_signal`).  These
tests swallow a real signal's exception and check that ``khop`` still
stops with the signal's status and one line.
"""

from __future__ import annotations

import os
import signal

import pytest

from khop.cli import main as cli
from khop.cli.terminal import Progress, SetupProgress
from khop.errors import Terminated, raise_lost_signal, signalled


def _swallowing(signum: int):
    """A command that gets ``signum``, swallows what its handler raises, then reports progress."""

    def command(args) -> int:
        try:
            os.kill(os.getpid(), signum)
            for _ in range(1000):  # the handler runs at the next bytecodes
                pass
        except BaseException:  # what C code that clears errors does to it
            pass
        with Progress(enabled=False, label="swallowed") as progress:
            for done in range(10):
                progress(done, 10)
        return 0

    return command


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_swallowed_signal_stops_the_command_at_its_next_progress(
    monkeypatch, capsys, signum, status
):
    monkeypatch.setitem(cli.COMMANDS, "analyze", _swallowing(signum))
    assert cli.main(["analyze"]) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("khop: interrupted;"), err


def test_a_command_without_a_signal_runs_to_its_end(monkeypatch):
    def command(args) -> int:
        with Progress(enabled=False, label="quiet") as progress:
            for done in range(10):
                progress(done, 10)
        with SetupProgress(enabled=False, label="quiet") as phase:
            phase("pairs")
        return 0

    monkeypatch.setitem(cli.COMMANDS, "analyze", command)
    assert cli.main(["analyze"]) == 0


def test_the_noted_signal_is_raised_once_as_its_own_exception():
    signalled(None)
    raise_lost_signal()  # nothing noted: nothing raised
    assert isinstance(signalled(signal.SIGTERM), Terminated)
    with pytest.raises(Terminated):
        raise_lost_signal()
    raise_lost_signal()  # raised once, then forgotten
    assert isinstance(signalled(signal.SIGINT), KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        SetupProgress(enabled=False, label="x")("phase")


def test_main_forgets_the_signals_of_an_earlier_call(monkeypatch):
    signalled(signal.SIGINT)  # an earlier, in-process run's, handled long ago

    def command(args) -> int:
        with Progress(enabled=False, label="later") as progress:
            progress(1, 1)
        return 0

    monkeypatch.setitem(cli.COMMANDS, "analyze", command)
    assert cli.main(["analyze"]) == 0


def _failing_import(over_ctrl_c: bool):
    def command(args) -> int:
        try:
            if over_ctrl_c:
                raise KeyboardInterrupt
            raise ValueError("a bad wheel")
        except BaseException:
            # As numpy reports a Ctrl-C during the import of its C parts.
            raise ImportError("PyCapsule_Import could not import module 'datetime'")  # noqa: B904

    return command


@pytest.mark.parametrize(("over_ctrl_c", "status", "words"), [
    (True, 130, "khop: interrupted;"),
    (False, 1, "khop: internal error: ImportError"),
])  # fmt: skip
def test_an_import_error_over_a_ctrl_c_is_an_interruption(
    monkeypatch, capsys, over_ctrl_c, status, words
):
    monkeypatch.delenv("KHOP_DEBUG", raising=False)
    monkeypatch.setitem(cli.COMMANDS, "analyze", _failing_import(over_ctrl_c))
    assert cli.main(["analyze"]) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(words), err


#: A command whose Ctrl-C lands in a ``__del__``, where Python reports an exception as
#: "ignored" with a traceback on stderr (as in a ctypes callback of numba's compiler).
_IGNORED = """
import os, signal, sys
from khop.cli import main as cli
from khop.cli.terminal import Progress

class Collected:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):
            pass

def command(args):
    Collected()  # collected at once: the handler raises inside __del__
    with Progress(enabled=False, label="collected") as progress:
        progress(1, 2)
    return 0

cli.COMMANDS["analyze"] = command
sys.exit(cli.main(["analyze"]))
"""


def test_a_signal_python_cannot_raise_is_one_line_not_an_ignored_traceback():
    # A process of its own: pytest's own unraisable hook would hide the traceback here.
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _IGNORED], capture_output=True, text=True)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 130, proc.stderr
    assert len(err) == 1 and err[0].startswith("khop: interrupted;"), proc.stderr
