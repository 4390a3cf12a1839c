"""References of the field-of-view planner: samples by five separate unprojections, the inside-sets as one dense
product, the greedy on dense weighted sets, and the coverage testing every sample against every patch
(``patchwrap.planning.fov`` computes the same by tiles)."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from patchwrap.cameras import Camera
from patchwrap.planning.fov import _COVERAGE_SAMPLES, _MAX_PATCHES, _MIN_GAIN, _SAMPLES, _Incidence, _Samples


def samples_reference(camera: Camera, mask: np.ndarray, count: int = _SAMPLES) -> _Samples:
    """``fov._samples`` with ``solid="exact"`` as five separate unprojections."""
    n_valid = int(mask.sum())
    step = max(1, int(math.sqrt(n_valid / count)))
    ys, xs = np.nonzero(mask[::step, ::step])
    xy = np.stack([xs * step, ys * step], axis=1).astype(np.float64)
    rays, ok = camera.unproject(xy)
    h = 0.5
    rx0, _ = camera.unproject(xy - [h, 0.0])
    rx1, _ = camera.unproject(xy + [h, 0.0])
    ry0, _ = camera.unproject(xy - [0.0, h])
    ry1, _ = camera.unproject(xy + [0.0, h])
    omega = np.linalg.norm(np.cross(rx1 - rx0, ry1 - ry0), axis=1) * step * step
    keep = ok & np.isfinite(omega)
    return _Samples(rays[keep], np.where(keep, omega, 0.0)[keep], np.stack([xs, ys], axis=1)[keep], step)


def dense_incidence(inside: _Incidence) -> np.ndarray:
    """(M, S) bool: an ``fov._Incidence`` by tiles as one dense map, in the samples' own order."""
    t = inside.tiles
    out = np.zeros((inside.full.shape[0], len(t.order)), dtype=bool)
    for k in range(len(t.bounds) - 1):
        cols = t.order[t.bounds[k] : t.bounds[k + 1]]
        out[np.ix_(inside.owners[k], cols)] = True
        if inside.blocks[k] is not None:
            out[np.ix_(inside.members[k], cols)] = inside.blocks[k].T > 0
    return out


def project_to_patch(R: np.ndarray, K_patch: np.ndarray, size: tuple[int, int], rays: np.ndarray) -> np.ndarray:
    """(M, S) bool: which rays (S, 3) fall inside each of M patches (R (M, 3, 3), one K_patch), as one (S, 3M)
    float32 product (``fov._inside`` by tiles; the test of ``fov._inside_block``)."""
    h, w = size
    f, cu, cv = K_patch[0, 0], K_patch[0, 2], K_patch[1, 2]
    q = rays.astype(np.float32) @ R.reshape(-1, 3).T.astype(np.float32)
    qx, qy, qz = (q[:, k::3].T for k in range(3))
    return ((qz > 0) & (f * qx >= (-0.5 - cu) * qz) & (f * qx < (w - 0.5 - cu) * qz)
            & (f * qy >= (-0.5 - cv) * qz) & (f * qy < (h - 0.5 - cv) * qz))


def greedy_reference(inside: np.ndarray, weights: np.ndarray, target: float, count: Optional[int]
                     ) -> tuple[list[int], float]:
    """Indices of greedily chosen candidates of a dense (M, S) ``inside`` and the share of ``weights`` they cover."""
    total = float(weights.sum())
    covered = np.zeros(inside.shape[1], dtype=bool)
    gains = inside.astype(np.float64) @ weights
    chosen: list[int] = []
    limit = _MAX_PATCHES if count is None else count
    share = 0.0
    while len(chosen) < limit:
        k = int(np.argmax(gains))
        if count is None and (gains[k] / total < _MIN_GAIN or share >= target):
            break
        if gains[k] <= 0 and count is None:
            break
        chosen.append(k)
        new = inside[k] & ~covered
        covered |= new
        share = float(weights[covered].sum() / total)
        gains -= inside[:, new].astype(np.float64) @ weights[new]
        gains[k] = -1.0
    return chosen, share


def fov_coverage_reference(camera: Camera, patches, mask: np.ndarray) -> tuple[float, float]:
    """``fov.fov_coverage`` testing every sample against every patch, with ``samples_reference``."""
    s = samples_reference(camera, mask, _COVERAGE_SAMPLES)
    seen = np.zeros(len(s.rays), dtype=bool)
    for p in patches:
        seen |= project_to_patch(p.R[None], p.K, p.size, s.rays)[0]
    return float(seen.mean()), float(s.solid_angle[seen].sum() / s.solid_angle.sum())
