"""Writing results files so that none is ever seen half-written.

:func:`atomic_write`: one file goes to a temporary name in its final folder
and is renamed into place (``os.replace``, atomic on POSIX) once complete.
A whole output folder is written fresh and swapped in by
:func:`khop.results.folder.write_folder`; the notes an interruption carries
about it (:data:`AFTER_SWAP`, :data:`NOT_WRITTEN`) are here.

A streamed run's ``results.nc`` is made by :func:`create_netcdf` (an
unlimited ``time`` dimension that :class:`khop.results.recording.SampleRecorder`
appends to) and read back, one variable slice at a time, through
:class:`StoredArray`.  numpy and netCDF4 are imported only there.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "AFTER_SWAP",
    "NOT_WRITTEN",
    "ROWS_SAMPLE",
    "StoredArray",
    "atomic_write",
    "create_netcdf",
    "ordinary_permissions",
    "rows_apart",
    "write_json",
]

#: The note an interruption carries when it came after the swap: the output is complete.
AFTER_SWAP = "the run is complete, in"
#: What an interruption before anything was swapped in leaves: the previous folder.
NOT_WRITTEN = "the output folder is as it was before this run"


def ordinary_permissions(path: Path, *, folder: bool = False) -> None:
    """Give a new file or folder the umask's permissions, as ``open`` and ``mkdir`` would."""
    # mkstemp and mkdtemp create private entries (0600, 0700); results are ordinary ones.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if folder else 0o666) & ~umask)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    os.close(fd)
    ordinary_permissions(Path(tmp))
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


#: Above this many characters, JSON lists of objects are written one object a line.
_JSON_INDENT_LIMIT = 2**20


def write_json(path: Path, data) -> Path:
    """Write ``data`` as indented JSON, atomically; returns ``path``.

    Indented throughout up to about a megabyte; above, as a large run's
    summary is, the top level stays indented and each object of a list is
    one line: ten times faster to write (the compact encoder is C, the
    indenting one Python), and still one agent a line to read or grep.
    """
    # Strict JSON: a NaN or infinity here is a bug upstream, not something to write.
    text = json.dumps(data, allow_nan=False)
    if len(text) <= _JSON_INDENT_LIMIT or not isinstance(data, dict):
        text = json.dumps(data, indent=2, allow_nan=False)
    else:
        text = _lines(data)
    text += "\n"
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path


def _lines(data: dict) -> str:
    """``data`` with its keys indented and every object of a list on a line of its own."""

    def value(v) -> str:
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            items = ",\n".join("    " + json.dumps(x, allow_nan=False) for x in v)
            return "[\n" + items + "\n  ]"
        return json.dumps(v, allow_nan=False)

    body = ",\n".join(f"  {json.dumps(k)}: {value(v)}" for k, v in data.items())
    return "{\n" + body + "\n}"


# ------------------------------------------------------------------ NetCDF
#: The largest HDF5 chunk of a variable of a results file (a read touches whole chunks).
HDF5_CHUNK_BYTES = 4 * 2**20


def create_netcdf(path: Path, layout, shapes: dict, rows: int):
    """A NetCDF-4 file of ``layout`` with no samples yet, open for appending along ``time``.

    Parameters
    ----------
    path : Path
    layout : khop.results.recording.Layout
        Dimensions, coordinates, per-agent values, the series and the attrs.
    shapes : dict
        Each series' shape of one sample, e.g. ``(n_pairs, N)``.
    rows : int
        Samples written at a time: the chunks along ``time``.

    Returns
    -------
    netCDF4.Dataset
        Open for writing; the caller closes it.

    Notes
    -----
    Written as ``xarray.Dataset.to_netcdf`` writes the same Dataset
    (``_FillValue`` NaN on floats, non-dimension coordinates named in each
    variable's ``coordinates`` attribute), so that xarray reads both alike.
    Every variable's CF attributes are those of :func:`khop.results.cf.variable_attrs`
    as ``to_xarray`` gives them; ``x_final`` is NaN, its ``time`` NaN, until
    the recorder writes the samples.
    """
    import netCDF4
    import numpy as np

    from khop.results.cf import variable_attrs

    nc = netCDF4.Dataset(path, "w", format="NETCDF4")
    try:
        nc.createDimension("time", None)
        for name, size in layout.dims.items():
            nc.createDimension(name, size)
        var = nc.createVariable(
            "time", "f8", ("time",), fill_value=np.nan, chunksizes=(max(rows, 512),)
        )
        var.setncatts(variable_attrs("time"))
        aux = {name: dims for name, (dims, _) in layout.coords.items() if dims != (name,)}

        def coordinates(var, dims) -> None:
            names = [c for c, c_dims in aux.items() if set(c_dims) <= set(dims)]
            if names:
                var.coordinates = " ".join(names)

        def static(name, dims, values) -> None:
            values = np.asarray(values)
            kind = str if values.dtype == object else values.dtype
            fill = np.nan if values.dtype.kind == "f" else None
            var = nc.createVariable(name, kind, dims, fill_value=fill)
            if name not in layout.coords:
                coordinates(var, dims)
            var.setncatts(variable_attrs(name))
            var[:] = values

        # In xarray's order: coordinates, the series, the per-agent values.
        for name, (dims, values) in layout.coords.items():
            static(name, dims, values)
        for name, dims in layout.series.items():
            chunks = _chunks(rows, shapes[name])
            var = nc.createVariable(
                name, "f8", ("time", *dims), fill_value=np.nan, chunksizes=chunks
            )
            coordinates(var, ("time", *dims))
            var.setncatts(variable_attrs(name))
        for name, (dims, values) in layout.static.items():
            static(name, dims, values)
        nc["x_final"].setncattr("time", np.nan)
        nc.setncatts(layout.attrs)
        nc.sync()  # the header on disk now: a run killed before its first samples is described
    except BaseException:
        nc.close()
        raise
    return nc


def _chunks(rows: int, shape: tuple) -> tuple:
    """HDF5 chunks of a series: ``rows`` samples, fewer, or a slice of one, within 4 MiB."""
    import math

    if not shape:
        return (max(rows, 512),)
    per = math.prod(shape) * 8
    t = max(1, min(rows, HDF5_CHUNK_BYTES // max(per, 1)))
    lead = shape[0]
    if t == 1 and per > HDF5_CHUNK_BYTES:
        # Equal slices: HDF5 stores an edge chunk whole, so a ragged last one wastes space.
        pieces = math.ceil(per / HDF5_CHUNK_BYTES)
        lead = math.ceil(shape[0] / pieces)
    return tuple(max(1, int(c)) for c in (t, lead, *shape[1:]))


class StoredArray:
    """A float variable of a results file, read when indexed (``a[-1]``, ``np.asarray(a)``).

    What a streamed run's :class:`~khop.results.trajectory.Trajectory` holds instead
    of arrays, so that the result of a long run takes no memory until read.
    Each read opens the file, so a renamed folder is followed by
    :meth:`moved`.
    """

    __slots__ = ("name", "path", "shape")

    def __init__(self, path: Path, name: str, shape: tuple[int, ...]):
        self.path, self.name, self.shape = Path(path), name, tuple(shape)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def dtype(self):
        import numpy as np

        return np.dtype(float)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        import netCDF4
        import numpy as np

        if isinstance(key, int) and key < 0:
            key += self.shape[0]
        with netCDF4.Dataset(self.path) as nc:
            var = nc[self.name]
            var.set_auto_mask(False)
            return np.asarray(var[key])

    def __array__(self, dtype=None, copy=None):
        values = self[...]
        return values if dtype is None else values.astype(dtype)

    def moved(self, path: Path) -> StoredArray:
        """The same variable in the file now at ``path``."""
        return StoredArray(path, self.name, self.shape)

    def __repr__(self) -> str:
        return f"StoredArray({str(self.path)!r}, {self.name!r}, shape={self.shape})"


#: ``summary.json`` keeps its per-agent rows while the file stays under this many bytes.
SUMMARY_MAX_BYTES = 1_000_000


def write_summary(
    path: Path, data: dict, rows_path: Path, *, columns: dict[str, list] | None = None
) -> dict[str, Path]:
    """Write a run's summary: its rows inside while it stays under :data:`SUMMARY_MAX_BYTES`.

    Above, the rows (``data["agents"]``) go to ``rows_path`` as CSV, one line per
    agent, its columns the rows' keys (a value that is not a number, text or
    null as JSON), and the summary names that file in ``agents_file`` with an
    empty ``agents``: a summary that any reader opens at once, at any n.

    ``columns`` (key -> every row's value, in order; not empty), if given, are
    the rows instead of ``data["agents"]``: written column by column to the
    CSV (:func:`write_columns_csv`, the bytes of :func:`write_rows_csv` of
    their rows), made into rows only for the JSON.

    Returns
    -------
    dict
        ``{"summary": path}``, and ``"agents": rows_path`` when the rows went there.
    """
    if columns is None:
        rows = data.get("agents") or []
        count, sample = len(rows), rows[:ROWS_SAMPLE]
    else:
        count, sample = len(next(iter(columns.values()))), row_dicts(columns, 0, ROWS_SAMPLE)
    if not rows_apart(sample, count):
        if columns is not None:
            data = {**data, "agents": row_dicts(columns)}
        return {"summary": write_json(path, data)}
    if columns is None:
        write_rows_csv(rows_path, rows)
    else:
        write_columns_csv(rows_path, columns)
    trimmed = {**data, "agents": [], "agents_file": rows_path.name}
    return {"summary": write_json(path, trimmed), "agents": rows_path}


def row_dicts(columns: dict[str, list], start: int = 0, stop: int | None = None) -> list[dict]:
    """Rows ``start:stop`` of ``columns`` (key -> every row's value, in order) as dicts,
    each dict's keys in ``columns``' order."""
    names = list(columns)
    picked = [values[start:stop] for values in columns.values()]
    return [dict(zip(names, row, strict=True)) for row in zip(*picked, strict=True)]


#: How many of its first rows measure a summary's size (:func:`rows_apart`).
ROWS_SAMPLE = 64


def rows_apart(sample: list[dict], count: int) -> bool:
    """Whether :func:`write_summary` puts ``count`` rows into their own CSV file.

    Parameters
    ----------
    sample : list of dict
        The first :data:`ROWS_SAMPLE` rows (all of them, if fewer), as
        ``summary.json`` holds them.
    count : int
        How many rows there are.

    Returns
    -------
    bool
        True when the rows, at the sample's mean size, come to more than
        :data:`SUMMARY_MAX_BYTES`: a report can say where they are before
        the summary is written.
    """
    # The size from the first rows: encoding every row of 10^5 agents only to measure it
    # would cost seconds.
    per_row = len(json.dumps(sample, allow_nan=False)) / max(1, len(sample))
    return per_row * count > SUMMARY_MAX_BYTES


def write_rows_csv(path: Path, rows: list[dict]) -> Path:
    """``rows`` (dicts with the same keys) as CSV with a header line, atomically.

    Parameters
    ----------
    path : Path
    rows : list of dict, length n_rows
        The columns are the first row's keys, in its order; a key a row
        lacks is an empty cell.  Each cell as :func:`_cell` makes it.

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    Columnar: the values are gathered a row at a time in C and transposed
    (:func:`_columns`), each column's cells are made at once
    (:func:`_column_cells`: most columns are written as they are), and
    ``csv.writer.writerows`` writes the lines in C, straight to the file.
    A loop over the rows that formatted each cell in Python took 9 s under
    cProfile for 10^5 agents of 43 columns (3 s without it, now 2.5 s: the
    rest is the writer's own formatting of 2 million floats).  The bytes
    are the same: the same writer quotes and formats every cell.
    """
    columns = list(rows[0]) if rows else []
    return _write_csv(path, columns, [_column_cells(v) for v in _columns(rows, columns)], len(rows))


def write_columns_csv(path: Path, columns: dict[str, list]) -> Path:
    """``columns`` (key -> every row's value, in order) as CSV, atomically.

    The bytes :func:`write_rows_csv` writes of the same rows (a dict per row,
    the keys in ``columns``' order), without making them: each column's cells
    at once (:func:`_column_cells`), the lines one at a time as the writer
    takes them.  For 10^5 agents of 43 columns the rows as dicts came to some
    200 MB, their columns gathered again as tuples to 70 MB more.
    """
    cells = [_column_cells(values) for values in columns.values()]
    return _write_csv(path, list(columns), cells, len(cells[0]) if cells else 0)


def _write_csv(path: Path, header: list, cells: list, count: int) -> Path:
    """The ``header`` line, then ``count`` lines of the columns ``cells``, atomically."""
    import csv

    def write(tmp: Path) -> None:
        # The default newline, as Path.write_text of the whole text wrote it.
        with open(tmp, "w", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(header)
            # No columns (rows of no keys): an empty line per row, as writerow([]) writes.
            writer.writerows(zip(*cells, strict=True) if cells else ([] for _ in range(count)))

    atomic_write(path, write)
    return path


def _columns(rows: list[dict], columns: list) -> list[tuple]:
    """The values of each of ``columns`` in every row, ``None`` where a row lacks the key.

    Returns
    -------
    list of tuple, length len(columns)
        Each of length n_rows.
    """
    from operator import itemgetter

    if len(columns) <= 1:  # itemgetter of one key gives the value, not a 1-tuple
        return [tuple(row.get(key) for row in rows) for key in columns]
    try:
        # One C call per row for all its values, then one transpose: twice as fast as
        # a comprehension per column.
        return list(zip(*map(itemgetter(*columns), rows), strict=True))
    except KeyError:  # some row lacks a key: an empty cell there
        return [tuple(row.get(key) for row in rows) for key in columns]


#: Cells of these types go to the CSV writer as they are: it formats the numbers
#: and writes None as an empty cell, as :func:`_cell` makes them.
_PLAIN_CELLS = frozenset({int, float, str, type(None)})


def _column_cells(values) -> list | tuple:
    """One column's cells, each as :func:`_cell` makes it, with one look at their types.

    Parameters
    ----------
    values : tuple, length n_rows
        The column's values, one per row.

    Returns
    -------
    tuple or list, length n_rows
        ``values`` itself when every value is a plain number, text or null
        (the usual column), booleans as JSON's ``true``/``false`` when the
        others are, else :func:`_cell` of each.
    """
    kinds = set(map(type, values))
    if kinds <= _PLAIN_CELLS:
        return values
    if kinds <= _PLAIN_CELLS | {bool}:
        # A flag column (state_rose_again): JSON's words without a json.dumps per cell.
        return ["true" if v is True else "false" if v is False else v for v in values]
    return [_cell(v) for v in values]


def _cell(value):
    """A CSV cell: a number or text as it is, null as empty, anything else as JSON."""
    if value is None:
        return ""
    if isinstance(value, (bool, dict, list, tuple)):
        return json.dumps(value, allow_nan=False)
    return value
