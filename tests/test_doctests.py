"""The examples in posesplat's docstrings run and print what they say."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["posesplat.adam", "posesplat.app", "posesplat.atomic", "posesplat.checkpoint", "posesplat.render", "posesplat.scene",
           "posesplat.report", "posesplat.ssim"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no examples: take it off the list"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
