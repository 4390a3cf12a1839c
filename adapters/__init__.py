"""Adapters that run foundation depth models inside PatchWrapper.

Each adapter wraps the user's own model object (built from the family's code, weights from a
local file), exposes its ``InputConstraints`` and converts inputs and outputs to the core
contract. They are registered by name (``patchwrap.model.registry``); third-party adapters arrive
through the ``patchwrap.adapters`` entry-point group.
"""

from .base import DepthAdapter, TrainOutput
from .callable import CallableAdapter
from .checkpoint import CheckpointReport, load_into, read_state_dict

__all__ = ["DepthAdapter", "TrainOutput", "CallableAdapter", "CheckpointReport", "load_into", "read_state_dict"]
