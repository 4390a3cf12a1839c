"""Checkpoints from local files only (``patchwrap.model.checkpoint``, re-exported where the adapters are)."""

from patchwrap.model.checkpoint import CHECKPOINT_SUFFIXES, CheckpointReport, load_into, looks_like_hub_name, read_state_dict

__all__ = ["CheckpointReport", "read_state_dict", "load_into", "looks_like_hub_name", "CHECKPOINT_SUFFIXES"]
