"""``khop plot``: the figures of a results file, redrawn into a folder."""

from __future__ import annotations

from pathlib import Path

from khop.errors import KhopInputError

__all__ = ["plot_command"]


def plot_command(path: Path, out: Path | None = None, *, agent=None) -> dict[str, Path]:
    """Draw the figures of ``path`` (a ``results.nc``) into ``out`` (default: ``figures/``
    beside it), swapped in whole; returns what was written, name -> path.

    Every figure of :data:`khop.plotting.RUN_FIGURES` that the file can give:
    ``graph.png`` needs the edges a file of an older khop lacks.  ``agent``
    (a label, as typed: ``"3"`` finds the int label 3) is the agent the
    graph figure highlights.

    Raises
    ------
    KhopInputError
        For a folder, a missing file, a scenario file, a file that is not khop
        results, or an ``agent`` it does not have.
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
        ds.close()
        raise KhopInputError(
            f"{path}: not a khop results file (missing {', '.join(sorted(missing))})"
        )
    if ds.sizes["time"] == 0:
        ds.close()
        raise KhopInputError(
            f"{path}: holds no samples (its run was stopped before the first was recorded): "
            "no figure to draw"
        )
    if agent is not None and str(agent) not in {str(a) for a in ds["agent"].values.tolist()}:
        ds.close()  # refused before drawing, whether or not the file has a graph to draw
        raise KhopInputError(f"{path}: --agent {agent!r} is not an agent of this run")
    out = Path(out) if out is not None else path.parent / FIGURES_FOLDER
    with ds:
        figures = plot_run(ds, agent=agent)
    return write_folder(
        out, lambda tmp: save_figures(figures, tmp), owns=lambda name: name.endswith(".png")
    )
