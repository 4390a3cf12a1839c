"""Merging: patch depths back into the source camera (per-layout merge geometry, cached), the streaming
Gaussian-weighted accumulator, per-patch scale alignment and the depth kinds ("z", "distance")."""
