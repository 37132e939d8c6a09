"""examples/notebooks/paper.ipynb runs clean: every cell, in a fresh kernel of this Python.

The notebook is committed without outputs; here it is executed with nbclient
in a temporary folder, and every output is read: no error, nothing on
stderr (no warning, no traceback), the run's repr says it is complete and
the ready-made progress bar reached the total.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "notebooks" / "paper.ipynb"

#: What the notebook may take here, kernel start included (it takes ~20 s on two cores).
BUDGET_S = 120


def test_the_committed_notebook_is_clean():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)


@pytest.fixture
def this_python(tmp_path, monkeypatch):
    """A ``python3`` kernel spec of this interpreter, found before any other.

    jupyter_client would replace a spec's bare ``python`` by ``sys.executable``,
    but a user's own ``python3`` spec (another Python's) would come first;
    ``JUPYTER_PATH`` is searched before every other folder.
    """
    spec = tmp_path / "jupyter" / "kernels" / "python3"
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    kernel = {"argv": argv, "display_name": "Python 3", "language": "python"}
    (spec / "kernel.json").write_text(json.dumps(kernel))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    return tmp_path


def _text(output) -> str:
    if output.output_type == "stream":
        return output.text
    return output.get("data", {}).get("text/plain", "")


def test_the_notebook_runs_clean(this_python):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # One more cell, not committed: which Python ran it.
    nb.cells.append(nbformat.v4.new_code_cell("import sys; print(sys.executable)"))
    work = this_python / "work"
    work.mkdir()
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(work)}}
    )
    start = time.perf_counter()
    client.execute()
    took = time.perf_counter() - start
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    errors = [o for o in outputs if o.output_type == "error"]
    assert not errors, [f"{o.ename}: {o.evalue}" for o in errors]
    stderr = [o.text for o in outputs if o.output_type == "stream" and o.name == "stderr"]
    assert not stderr, stderr  # no warning, no traceback
    texts = [_text(o) for o in outputs]
    assert Path(texts[-1].strip()).resolve() == Path(sys.executable).resolve()
    # The run's repr, and the finished bar (an HTML output updated in place).
    assert any(t.startswith("SimulationResult 'paper-consensus'") and "complete: True" in t
               for t in texts)  # fmt: skip
    bars = [o for o in outputs if "<progress" in o.get("data", {}).get("text/html", "")]
    assert len(bars) == 1 and "100%" in _text(bars[0])
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 3  # the figures drew
    assert took < BUDGET_S, f"the notebook took {took:.0f} s"
