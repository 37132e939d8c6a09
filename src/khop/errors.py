"""The one exception type khop raises for bad input, and the one for SIGTERM.

Every check of user input (a scenario file, a graph, gains, a step size)
raises :class:`KhopInputError` with a single line that names the problem and,
where it helps, what would be valid.  The command-line interface prints that
line and exits with status 2; library users can catch it like any
``ValueError``.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ["KhopInputError", "KhopWarning", "Terminated", "closest", "interruption"]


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


def closest(word: str, choices: Iterable[str]) -> str:
    """Return ``" (did you mean 'x'?)"`` for the nearest valid name, else ``""``."""
    match = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.5)
    return f" (did you mean '{match[0]}'?)" if match else ""
