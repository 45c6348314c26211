"""Where the test scenes of ../shared/data are (read in place, never copied), and a skip marker."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).parents[2] / "shared" / "data"
FOX = DATA / "fox"
SACRE = DATA / "sacre_coeur"


def needs(*paths: Path):
    """Skip marker for tests that read these folders of ../shared/data."""
    missing = [p for p in paths if not p.is_dir()]
    return pytest.mark.skipif(bool(missing), reason=f"test data not found: {missing[0] if missing else ''} "
                                                    "(expected ../shared/data relative to the repository root)")
