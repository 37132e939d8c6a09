"""``khop plot``: the figures of a results file, redrawn into a folder."""

from __future__ import annotations

from pathlib import Path

from khop.errors import KhopInputError

__all__ = ["plot_command"]


def plot_command(path: Path, out: Path | None = None) -> dict[str, Path]:
    """Draw the figures of ``path`` (a ``results.nc``) into ``out`` (default: ``figures/``
    beside it), swapped in whole; returns what was written, name -> path.

    Raises
    ------
    KhopInputError
        For a folder, a missing file, a scenario file, or a file that is not khop results.
    """
    import xarray as xr

    from khop.plotting import REQUIRED, plot_run, save_figures
    from khop.results.folder import FIGURES_FOLDER, write_folder

    path = Path(path)
    if path.is_dir():
        raise KhopInputError(f"{path}: is a folder; give the results.nc file inside it")
    if not path.is_file():
        raise KhopInputError(f"{path}: results file not found")
    if path.suffix.lower() == ".toml":
        raise KhopInputError(
            f"{path}: is a scenario file (TOML), not results; 'khop plot' redraws the figures "
            f"of a results.nc that 'khop run' wrote: run 'khop run {path}' first"
        )
    try:
        ds = xr.open_dataset(path)  # lazily: a large run's file is read as figures need it
    except Exception as exc:  # netCDF4/xarray raise many types for a bad file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise KhopInputError(f"{path}: not a readable NetCDF results file ({first})") from None
    missing = set(REQUIRED) - set(ds.variables)
    if missing:
        raise KhopInputError(
            f"{path}: not a khop results file (missing {', '.join(sorted(missing))})"
        )
    out = Path(out) if out is not None else path.parent / FIGURES_FOLDER
    with ds:
        figures = plot_run(ds)
    return write_folder(
        out, lambda tmp: save_figures(figures, tmp), owns=lambda name: name.endswith(".png")
    )
