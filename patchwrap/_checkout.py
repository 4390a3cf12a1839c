"""Import ``patchwrap.adapters``, ``patchwrap.evals`` and ``patchwrap.finetune`` from a source checkout.

The repository keeps ``adapters/``, ``evals/`` and ``finetune/`` beside ``patchwrap/`` (the design card's
layout); a wheel or an editable install maps them to ``patchwrap.*`` (``pyproject.toml``'s package-dir).
Run from a bare checkout (``PYTHONPATH=.``, nothing installed), this finder gives the same mapping. It
answers for those three names only, and only after every other finder has found nothing, so an
installed copy always wins.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from pathlib import Path

SUBPACKAGES = ("adapters", "evals", "finetune")


class CheckoutFinder(importlib.abc.MetaPathFinder):
    """Finds ``patchwrap.<name>`` in ``<root>/<name>/`` for the names of ``SUBPACKAGES``."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def find_spec(self, fullname, path=None, target=None):
        prefix, _, name = fullname.partition(".")
        if prefix != "patchwrap" or name not in SUBPACKAGES:
            return None
        folder = self.root / name
        return importlib.util.spec_from_file_location(fullname, folder / "__init__.py",
                                                      submodule_search_locations=[str(folder)])


def install(package_dir: Path) -> None:
    """Add the finder when ``package_dir`` (the ``patchwrap/`` folder) sits in a source checkout."""
    root = package_dir.parent
    if not ((root / "pyproject.toml").is_file() and all((root / n / "__init__.py").is_file() for n in SUBPACKAGES)):
        return
    if any(isinstance(f, CheckoutFinder) for f in sys.meta_path):
        return
    sys.meta_path.append(CheckoutFinder(root))
