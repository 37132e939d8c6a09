"""Writing results so that a folder always holds exactly one complete run.

Two levels:

* :func:`atomic_write`: one file goes to a temporary name in its final folder
  and is renamed into place (``os.replace``, atomic on POSIX) once complete.
* :func:`write_folder`: a whole output (``results.nc``, ``summary.json``,
  figures, report) is written into a fresh temporary folder beside the
  target, and swapped in only when every file is complete.  A previous run in
  that folder is replaced as a whole, never mixed with the new one; an error,
  Ctrl-C or SIGTERM part-way leaves the previous folder as it was and no
  temporary folder behind.

The swap is two renames (old folder aside, new folder in) followed by
removing the old one; only a crash of the machine between the two renames
could leave the target missing, with both folders still beside it.

A streamed run's ``results.nc`` is made by :func:`create_netcdf` (an
unlimited ``time`` dimension that :class:`khop.results.recording.SampleRecorder`
appends to) and read back, one variable slice at a time, through
:class:`StoredArray`.  numpy and netCDF4 are imported only there.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from khop.errors import KhopInputError

__all__ = [
    "AFTER_SWAP",
    "OUTPUT_NAMES",
    "StoredArray",
    "atomic_write",
    "available_memory",
    "STUDY_FOLDERS",
    "SWEEP_NAMES",
    "check_output_folder",
    "copy_json",
    "create_netcdf",
    "write_folder",
    "write_json",
]

#: The robustness sweeps (``khop study <name>``), and the folders every study
#: writes into inside a run's folder (``study`` is ``khop study dt``'s).
SWEEP_NAMES = ("delay", "loss", "noise", "disturbance")
STUDY_FOLDERS = ("study", *(f"study-{name}" for name in SWEEP_NAMES))

#: What khop writes into an output folder, by any command.  A folder holding
#: anything else is not khop's to replace.
OUTPUT_NAMES = frozenset(
    {
        "results.nc",
        "summary.json",
        "report.html",
        "figures",
        "animation.gif",
        "animation.mp4",
        "compare.json",
        "study_dt.json",
        "study_dt.png",
        *(f"study_{sweep}.{ext}" for sweep in SWEEP_NAMES for ext in ("json", "png")),
        # The default folders of compare and the studies, inside a run's folder.
        "compare",
        *STUDY_FOLDERS,
    }
)


#: The note an interruption carries when it came after the swap: the output is complete.
AFTER_SWAP = "the run is complete, in"


def available_memory() -> int | None:
    """Bytes of memory the machine can give a new allocation now, or None if unknown.

    Linux's ``MemAvailable`` (free memory plus the caches it can drop); where
    there is no ``/proc/meminfo``, the free physical pages (an underestimate
    on systems that cache much).
    """
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _ordinary_permissions(path: Path, *, folder: bool = False) -> None:
    # mkstemp and mkdtemp create private entries (0600, 0700); results are ordinary ones.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if folder else 0o666) & ~umask)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    os.close(fd)
    _ordinary_permissions(Path(tmp))
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def copy_json(value):
    """A copy of JSON-like data (dicts, lists, scalars): ``copy.deepcopy`` without its
    memo, which took seconds on the summary of 10^4 agents."""
    if isinstance(value, dict):
        return {k: copy_json(v) if isinstance(v, (dict, list)) else v for k, v in value.items()}
    if isinstance(value, list):
        return [copy_json(v) if isinstance(v, (dict, list)) else v for v in value]
    return value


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


def _existing_ancestor(path: Path) -> Path:
    while not os.path.lexists(path):
        path = path.parent
    return path


def _owned(name: str) -> bool:
    return name in OUTPUT_NAMES


def _temporary(name: str) -> bool:
    """khop's own leftovers (``.name.xxxx.part`` / ``.old``), not a user's hidden files."""
    return name.startswith(".") and name.endswith((".part", ".old"))


def check_output_folder(folder: Path, *, owns: Callable[[str], bool] = _owned) -> Path:
    """Refuse, before any work, an output folder khop could not write or must not replace.

    Creates nothing: the folder (and its parents) appear only when a run's
    files are complete.  ``owns(name)`` says whether an entry of an existing
    folder is one khop writes (by default, the names in :data:`OUTPUT_NAMES`).

    Returns
    -------
    Path
        The folder as an absolute path without ``.`` or ``..``.

    Raises
    ------
    KhopInputError
        If ``folder`` is a file or a symbolic link, is (or contains) the
        current folder, holds files khop does not write (hidden ones too),
        or its parent cannot be written.
    """
    given = folder
    folder = Path(os.path.abspath(folder))
    if folder.is_symlink():
        raise KhopInputError(
            f"output folder {given} is a symbolic link; give the folder it points to, "
            f"{os.path.realpath(folder)}"
        )
    cwd = Path.cwd()
    if folder == cwd or folder in cwd.parents:
        raise KhopInputError(
            f"output folder {given} is the current folder or contains it; khop replaces its "
            "output folder as a whole: give a new subfolder, e.g. --out results/run"
        )
    if folder.exists():
        if not folder.is_dir():
            raise KhopInputError(f"output folder {given} is a file; give a folder")
        foreign = sorted(
            p.name for p in folder.iterdir() if not owns(p.name) and not _temporary(p.name)
        )
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise KhopInputError(
                f"output folder {given} holds files khop did not write ({shown}); "
                "khop replaces its output folder as a whole: give another --out"
            )
    # The new folder is made, and the old one moved aside, in the parent.
    base = _existing_ancestor(folder.parent)
    if not base.is_dir():
        raise KhopInputError(f"output folder {given}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise KhopInputError(f"cannot write to output folder {given}: permission denied in {base}")
    return folder


def write_folder(
    folder: str | Path,
    write: Callable[[Path], dict[str, Path]],
    *,
    keep: Iterable[str] = (),
    owns: Callable[[str], bool] = _owned,
) -> dict[str, Path]:
    """Write an output into a fresh folder beside ``folder``, then swap it in.

    Parameters
    ----------
    folder : path
        The output folder; replaced as a whole if it exists.
    write : callable
        ``write(tmp) -> {name: path under tmp}`` writes every file of the output.
    keep : iterable of str
        Entries of an existing ``folder`` that belong to other outputs (a
        run's ``compare/`` and ``study/`` folders) and move over to the new one.
    owns : callable
        As in :func:`check_output_folder`.

    Returns
    -------
    dict
        ``write``'s names, with the paths they have after the swap.
    """
    folder = check_output_folder(Path(folder), owns=owns)
    created = []  # parents made for the temporary folder, removed again on failure
    parent = folder.absolute().parent
    for p in reversed([parent, *parent.parents]):
        if not p.exists():
            p.mkdir()
            created.append(p)
    tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder.name}.", suffix=".part"))
    aside = None  # where the previous output waits while the new one moves in
    moved: list[str] = []
    try:
        _ordinary_permissions(tmp, folder=True)
        written = write(tmp)
        if folder.exists():
            for name in keep:
                if (folder / name).exists() and not (tmp / name).exists():
                    os.replace(folder / name, tmp / name)
                    moved.append(name)
            aside = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder.name}.", suffix=".old"))
            os.replace(folder, aside / folder.name)
        os.replace(tmp, folder)
    except BaseException:
        _roll_back(folder, tmp, aside, moved, created)
        raise
    try:
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
    except BaseException as exc:
        # Interrupted after the swap: the new output is in place, complete; say so,
        # and still remove the previous one.
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
        exc.add_note(f"{AFTER_SWAP} {folder}")
        raise
    return {name: folder / path.relative_to(tmp) for name, path in written.items()}


def _roll_back(folder: Path, tmp: Path, aside: Path | None, moved: list, created: list) -> None:
    """Undo a failed :func:`write_folder`: each step on its own, so that one failing
    step does not leave the temporary folders behind."""
    steps = []
    if aside is not None and (aside / folder.name).exists() and not folder.exists():
        steps.append(lambda: os.replace(aside / folder.name, folder))  # the previous output back
    for name in moved:
        steps.append(lambda name=name: os.replace(tmp / name, folder / name))
    for leftover in (tmp, aside):
        if leftover is not None:
            steps.append(lambda leftover=leftover: shutil.rmtree(leftover, ignore_errors=True))
    for step in steps:
        try:
            step()
        except OSError:
            pass
    for p in reversed(created):
        try:
            p.rmdir()
        except OSError:
            break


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
    """
    import netCDF4
    import numpy as np

    nc = netCDF4.Dataset(path, "w", format="NETCDF4")
    try:
        nc.createDimension("time", None)
        for name, size in layout.dims.items():
            nc.createDimension(name, size)
        var = nc.createVariable(
            "time", "f8", ("time",), fill_value=np.nan, chunksizes=(max(rows, 512),)
        )
        var.units = "s"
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
        for name, (dims, values) in layout.static.items():
            static(name, dims, values)
        nc.setncatts(layout.attrs)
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
