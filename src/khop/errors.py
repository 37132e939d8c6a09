"""The one exception type khop raises for bad input, and the one for SIGTERM.

Every check of user input (a scenario file, a graph, gains, a step size)
raises :class:`KhopInputError` with a single line that names the problem and,
where it helps, what would be valid.  The command-line interface prints that
line and exits with status 2; library users can catch it like any
``ValueError``.
"""

from __future__ import annotations

import difflib
import threading
from collections.abc import Iterable

__all__ = [
    "KhopInputError",
    "KhopWarning",
    "Terminated",
    "closest",
    "interrupted_behind",
    "raise_lost_signal",
    "raise_on_signals",
    "signalled",
    "listed",
    "interruption",
]


class KhopInputError(ValueError):
    """Bad input: a one-line message that says what is wrong and what is valid.

    Attributes
    ----------
    detail : str
        The message without the context it was raised in (the scenario's
        file, the comparison's run): what a study lists as the reason a run
        was refused, so nobody has to split messages apart.
    """

    def __init__(self, message: str, *, detail: str | None = None):
        super().__init__(message)
        self.detail = message if detail is None else detail

    def within(self, context: str) -> KhopInputError:
        """The same error, its message prefixed with where it happened (``context: ...``)."""
        return KhopInputError(f"{context}: {self}", detail=self.detail)


class KhopWarning(UserWarning):
    """A setting khop accepts but the paper's guarantees do not cover."""


class Terminated(BaseException):
    """SIGTERM, raised where the process is, as Ctrl-C raises ``KeyboardInterrupt``.

    So that every engine unwinds the same way for both: the recorder keeps
    the samples so far, a partial folder is swapped in or the previous one
    stays, and the CLI exits with 143 (130 for Ctrl-C).
    """


def interruption(signum: int) -> BaseException:
    """The exception a signal unwinds with: :class:`Terminated` for SIGTERM, else Ctrl-C's."""
    import signal

    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


#: The signals the command line's handlers raised on (SIGINT, SIGTERM), until it forgets them.
_RAISED: list[int] = []


def signalled(signum: int | None) -> BaseException | None:
    """Note that a handler raises on ``signum`` and return what it raises; None forgets them.

    The command line's SIGINT and SIGTERM handlers raise through here. An
    exception raised inside Python code that C code called and cleared the
    error of (an attribute lookup during an import, say) is lost, and with
    it the user's Ctrl-C: :func:`raise_lost_signal` raises it again.
    """
    if signum is None:
        _RAISED.clear()
        return None
    _RAISED.append(signum)
    return interruption(signum)


def raise_lost_signal() -> None:
    """Raise again a Ctrl-C or SIGTERM that a handler raised but that never unwound.

    Called where work goes on only if no interruption unwound it (the command
    line's progress callbacks): a signal noted by :func:`signalled` and still
    pending there was swallowed on its way up.
    """
    # Signals are handled in the main thread; another thread's callbacks are not its.
    if _RAISED and threading.current_thread() is threading.main_thread():
        signum = _RAISED[-1]
        _RAISED.clear()
        raise interruption(signum)


def raise_on_signals():
    """Make SIGINT and SIGTERM raise, noted, for the command line; returns the undo.

    In the main thread (else nothing is changed): Ctrl-C raises
    ``KeyboardInterrupt`` as Python's own handler does, SIGTERM
    :class:`Terminated`, each through :func:`signalled`, so that one lost on its
    way up is raised again (:func:`raise_lost_signal`).  A Ctrl-C ignored by
    whoever started the process (a background job) stays ignored.  Where Python
    cannot raise (a ctypes callback, as numba's compiler makes; a ``__del__``),
    it reports the handler's exception as "ignored" with a traceback on stderr:
    that report is left out for these two, which are raised again anyway.

    Returns
    -------
    callable
        Puts back the handlers and the unraisable hook, and forgets the noted signals.
    """
    import signal
    import sys

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    signalled(None)

    def handler(signum, frame):
        raise signalled(signum)

    def hook(unraisable) -> None:
        if not isinstance(unraisable.exc_value, (KeyboardInterrupt, Terminated)):
            unraisable_before(unraisable)

    unraisable_before, sys.unraisablehook = sys.unraisablehook, hook
    before = {
        s: signal.signal(s, handler)
        for s in (signal.SIGINT, signal.SIGTERM)
        if s == signal.SIGTERM or signal.getsignal(s) is not signal.SIG_IGN
    }

    def restore() -> None:
        signalled(None)
        sys.unraisablehook = unraisable_before
        for s, previous in before.items():
            if previous is not None:  # None: a handler set outside Python
                signal.signal(s, previous)

    return restore


def interrupted_behind(exc: BaseException | None) -> bool:
    """Whether a Ctrl-C or SIGTERM lies behind ``exc``: itself, or its cause or context at any
    depth.

    numpy, for one, reports a Ctrl-C during the import of its C parts as an
    ``ImportError`` raised while handling it: that is the user's interruption,
    not a bug.
    """
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, (KeyboardInterrupt, Terminated)):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def listed(labels, limit: int = 8) -> str:
    """Up to ``limit`` labels for a message, ``'a', 'b', 'c' ...``: a one-line message names
    a few agents, never all of 10^5."""
    shown = ", ".join(repr(lab) for lab in list(labels[:limit]))
    return shown + (" ..." if len(labels) > limit else "")


def closest(word: str, choices: Iterable[str]) -> str:
    """Return ``" (did you mean 'x'?)"`` for the nearest valid name, else ``""``."""
    match = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.5)
    return f" (did you mean '{match[0]}'?)" if match else ""
