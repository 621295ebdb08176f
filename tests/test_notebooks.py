"""The notebooks execute top to bottom (``tests/test_figures.py`` checks ``eco-jax figures``).

They need the ``notebooks`` extra (matplotlib, nbclient, nbformat, ipykernel) and skip without
it. They are slow (each notebook compiles ECO and runs it on the bundled sample) and run once,
under ``--dtype float64`` (the notebooks set x64 themselves).
"""

from pathlib import Path

import pytest

from . import helpers

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT = 300  # s, per cell (a notebook takes well under a minute on an idle 2-core machine)


def test_every_notebook_is_listed():
    names = {p.stem for p in NOTEBOOKS}
    assert {"quickstart", "where_errors_arise", "weight_sweep", "ablations", "closed_loop"} <= names


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, x64, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    pytest.importorskip("matplotlib")
    book = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in book.cells if c.cell_type == "code"), "stored outputs"
    assert book.metadata["kernelspec"]["name"] == "python3"
    if path.stem == "torch_training":
        pytest.importorskip("torch")
    monkeypatch.setenv("ECO_JAX_LOGS", str(helpers.SHARED_LOGS))  # where a notebook trains
    client = nbclient.NotebookClient(
        book,
        timeout=CELL_TIMEOUT,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    errors = [o for c in book.cells for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    images = [
        o for c in book.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})
    ]
    assert images, "a notebook draws at least one figure"
