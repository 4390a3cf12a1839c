"""The examples in the camera modules' docstrings run and print what they show."""

from __future__ import annotations

import doctest
import importlib

import pytest

#: The modules of patchwrap.cameras whose docstrings carry ``>>>`` examples.
MODULES = ["pinhole", "opencv", "fisheye", "mei", "equirectangular", "distortion", "dict_form"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(f"patchwrap.cameras.{name}")
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
