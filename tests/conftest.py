"""Shared test helpers: where the real frames live, and what happens when they are missing.

Model stand-ins shared by several test modules live in standins.py: test modules import them from there
(``from standins import FakeCamera``), not from one another."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# the model stand-ins shared by several test modules (tests/standins.py): their asserts report like the tests'
pytest.register_assert_rewrite("standins")

#: Real KITTI, nuScenes and NYU frames, beside the checkout (never copied into the project).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def require_data(name: str) -> Path:
    """The folder of one data set; skips the test without it, but fails in CI, where it must exist."""
    folder = SHARED_DATA / name
    if not (folder / "manifest.json").is_file():
        message = f"real data folder {folder} is missing"
        if os.environ.get("CI"):
            pytest.fail(message + " (CI must run beside ../shared/data)")
        pytest.skip(message)
    return folder
