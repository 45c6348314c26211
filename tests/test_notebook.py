"""notebooks/walkthrough.ipynb runs end to end, headless (its time is the machine's: not asserted)."""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbclient import NotebookClient
import pytest

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "walkthrough.ipynb"


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if o.get("output_type") == "stream":
                out.append(o.get("text", ""))
            elif "text/plain" in o.get("data", {}):
                out.append(o["data"]["text/plain"])
    return "\n".join(out)


def test_walkthrough_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the notebook's working folder goes there
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert nb.metadata.kernelspec.name == "python3"
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit the notebook without outputs"
    client = NotebookClient(nb, timeout=150, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError naming the cell if any cell fails (timeout: a hang)
    for cell in nb.cells:
        assert not any(o.get("output_type") == "error" for o in cell.get("outputs", []))
    text = _text(nb)
    assert str(tmp_path) in text and list(tmp_path.glob("posesplat-walkthrough-*/refined/refine.rrd"))
    assert "steps in" in text and "Rerun logging took" in text
    assert "before:" in text and "after:" in text
    figures = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert figures >= 3  # per-image PSNR, per-image errors, renders beside photos


def test_walkthrough_uses_only_public_names():
    """The notebook imports nothing from posesplat's modules and uses only names in posesplat.__all__."""
    import ast

    import posesplat

    nb = nbformat.read(NOTEBOOK, as_version=4)
    used = set()
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        for node in ast.walk(ast.parse(cell.source)):
            if isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith("posesplat"), f"imports from {node.module}"
            elif isinstance(node, ast.Import):
                assert all(a.name == "posesplat" or not a.name.startswith("posesplat") for a in node.names)
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "posesplat":
                used.add(node.attr)
    assert used, "the walk found no use of posesplat"
    assert used <= set(posesplat.__all__), sorted(used - set(posesplat.__all__))
    assert all(callable(getattr(posesplat, name)) for name in used)
