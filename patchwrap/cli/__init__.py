"""The ``patchwrap`` command: ``predict``, ``eval``, ``demo`` and ``adapters``."""

from .commands import main

__all__ = ["main"]
