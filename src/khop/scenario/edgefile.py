"""Edge files: a communication graph as one edge a line, read without numerics.

``[network] edges_file = "ring.txt"`` names such a file, relative to the
scenario file.  The formats accepted are the common ones: whitespace or CSV
columns, ``#`` comments, and networkx's edgelist (``write_edgelist``), whose
data column is ignored.
"""

from __future__ import annotations

from pathlib import Path

from khop.errors import KhopInputError

__all__ = ["read_edges"]


def read_edges(path: str | Path) -> tuple[tuple[int | str, int | str], ...]:
    """Read an edge file: one ``a b`` per line, whitespace or comma separated.

    ``#`` starts a comment; blank lines are skipped; further columns (a
    networkx edgelist's data ``{...}``, a weight) are ignored.  Labels that
    read as integers are integers, the rest strings.

    Raises
    ------
    KhopInputError
        For a missing or unreadable file, or a line without two labels (with
        its number).
    """
    path = Path(path)
    where = f"[network] edges_file {str(path)!r}"
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise KhopInputError(f"{where}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KhopInputError(f"{where}: cannot read it ({exc})") from None
    edges = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f for f in (line.split(",") if "," in line else line.split()) if f.strip()]
        if len(fields) < 2 or fields[0].strip().startswith("{"):
            raise KhopInputError(
                f"{where}, line {number}: {line!r} is not an edge; give two labels, 'a b' or 'a,b'"
            )
        edges.append(tuple(_label_of(f.strip()) for f in fields[:2]))
    if not edges:
        raise KhopInputError(f"{where}: no edges in the file")
    return tuple(edges)


def _label_of(text: str) -> int | str:
    try:
        return int(text)
    except ValueError:
        return text.strip("'\"")
