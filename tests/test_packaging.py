"""pyproject.toml: every third-party module the package imports is a declared runtime dependency, so
a plain ``pip install .`` (without the test extra) runs."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]
# import name -> distribution name, where they differ
DISTRIBUTION = {"cv2": "opencv-python-headless", "yaml": "pyyaml", "rerun": "rerun-sdk"}
# imported only inside ``try: ... except ImportError`` with a fallback (Pillow: image headers, else
# OpenCV; rerun-notebook: the inline viewer, else a line saying how to open the recording)
OPTIONAL = {"PIL", "rerun_notebook"}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _declared() -> set[str]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    return {re.split(r"[<>=!~;\[ ]", d, maxsplit=1)[0].strip().lower() for d in deps}


def test_every_imported_third_party_module_is_a_runtime_dependency():
    imported = set().union(*(_imports(p) for p in (ROOT / "posesplat").rglob("*.py")))
    third_party = {m for m in imported if m not in sys.stdlib_module_names and m != "posesplat"} - OPTIONAL
    missing = {m for m in third_party if DISTRIBUTION.get(m, m).lower() not in _declared()}
    assert not missing, f"imported by posesplat but not in pyproject's dependencies: {sorted(missing)}"


def test_the_optional_modules_are_imported_only_where_their_absence_is_handled():
    for path in (ROOT / "posesplat").rglob("*.py"):
        tree = ast.parse(path.read_text())
        guarded = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Try) and any(
                    isinstance(h.type, ast.Name) and h.type.id in ("ImportError", "ModuleNotFoundError")
                    for h in node.handlers):
                guarded |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = {a.name.split(".")[0] for a in node.names} if isinstance(node, ast.Import) else \
                    {(node.module or "").split(".")[0]}
                if names & OPTIONAL:
                    assert id(node) in guarded, f"{path.name}:{node.lineno} imports {names & OPTIONAL} unguarded"
