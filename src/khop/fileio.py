"""Writing files so that a failed or interrupted write never leaves a partial result.

Each file goes to a temporary name in its final folder and is renamed into
place (``os.replace``, atomic on POSIX) only once it is complete.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from khop.errors import KhopInputError

__all__ = ["atomic_write", "check_writable", "write_json"]


def check_writable(folder: Path) -> None:
    """Create ``folder`` and make sure a file can be written there, before any work."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".khop-probe-"):
            pass
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise KhopInputError(f"cannot write to output folder {folder}: {reason}") from None


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    os.close(fd)
    # mkstemp creates the file private (0600); results are ordinary files.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json(path: Path, data) -> Path:
    """Write ``data`` as indented JSON, atomically; returns ``path``."""
    # Strict JSON: a NaN or infinity here is a bug upstream, not something to write.
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path
