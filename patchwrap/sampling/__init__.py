"""Sampling: what every patch pixel reads from the source (per-layout geometry, cached), colour patches by
``grid_sample`` or slicing, and ground-truth depth into the patch cameras."""
