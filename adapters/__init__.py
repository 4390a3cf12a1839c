"""Adapters that run foundation depth models inside PatchWrapper.

Each adapter wraps the user's own model object (built from the family's code, weights from a
local file), exposes its ``InputConstraints`` and converts inputs and outputs to the core
contract (``patchwrap.model.adapter``; ``patchwrap.DepthAdapter`` at the top level). They are
registered by name (``patchwrap.model.registry``); third-party adapters arrive through the
``patchwrap.adapters`` entry-point group.
"""
