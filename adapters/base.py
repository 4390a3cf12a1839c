"""The adapter contract, where the family adapters import it: ``DepthAdapter`` and ``TrainOutput``
live in the core (``patchwrap.model.adapter``), which depends on nothing above it."""

from patchwrap.model.adapter import DepthAdapter, TrainOutput

__all__ = ["DepthAdapter", "TrainOutput"]
