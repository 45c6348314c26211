"""Fixtures several test files share: the demo scene, built once per session (per xdist worker),
and a text copy of its model. Tests that write next to the demo build their own."""

from __future__ import annotations

from pathlib import Path

import pycolmap
import pytest

import posesplat

REPO = Path(__file__).resolve().parents[1]
# An editable install of another clone redirects `import posesplat` there (its import hook comes
# before sys.path): the tests would pass or fail on that code, not this checkout's.
if Path(posesplat.__file__).resolve().parent != REPO / "posesplat":
    pytest.exit(f"posesplat is imported from {Path(posesplat.__file__).parent}, not from this checkout ({REPO}); "
                f"install it here first: pip install --no-build-isolation -e {REPO} (or bash scripts/setup.sh)",
                returncode=4)

from posesplat.demo import make_demo  # noqa: E402


def demo_scene_dir(tmp_path_factory) -> Path:
    """The session's demo scene folder (``sparse/0``, ``reference/0``, ``images``), made on first use."""
    folder = tmp_path_factory.getbasetemp() / "posesplat-demo-scene"
    if not (folder / "sparse" / "0").is_dir():
        make_demo(folder)
    return folder


@pytest.fixture(scope="session")
def demo(tmp_path_factory) -> Path:
    """The demo scene, read only: a test that writes into it must make its own."""
    return demo_scene_dir(tmp_path_factory)


@pytest.fixture(scope="session")
def text_model(demo, tmp_path_factory) -> Path:
    """The demo's ``sparse/0`` written by pycolmap as a text model."""
    out = tmp_path_factory.mktemp("text-model")
    pycolmap.Reconstruction(str(demo / "sparse" / "0")).write_text(str(out))
    assert (out / "cameras.txt").is_file() and (out / "images.txt").is_file()
    return out
