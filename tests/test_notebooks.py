"""The notebooks execute top to bottom (their cells assert what they show)."""

from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_the_three_notebooks_exist():
    assert [p.name for p in NOTEBOOKS] == ["01_tsallis_and_sparsity.ipynb", "02_stretch_reach_walkthrough.ipynb",
                                           "03_the_pieces_in_your_project.ipynb"]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_without_error(path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError naming the failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors


#: What a stored output must not hold: a local path (the machine it ran on) or a warning a
#: reader takes for an error.
FORBIDDEN_IN_OUTPUTS = ("/work/", "/home/", "/tmp/", "site-packages", "Warning", "Failed to import", "XDG_RUNTIME_DIR")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_stored_outputs_hold_no_local_path_or_warning(path):
    import json

    nb = json.loads(path.read_text())
    for i, cell in enumerate(nb["cells"]):
        for out in cell.get("outputs", []):
            text = "".join(out.get("text", "")) + "".join(out.get("data", {}).get("text/plain", ""))
            bad = [s for s in FORBIDDEN_IN_OUTPUTS if s in text]
            assert not bad, f"{path.name} cell {i}: stored output holds {bad}: {text[:200]!r}"
