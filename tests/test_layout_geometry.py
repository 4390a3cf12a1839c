"""The per-layout geometry cache (patchwrap.sampling.geometry): cached and uncached paths agree bit for bit, the cache
is keyed by what the geometry depends on and bounded, and predict streams batches through it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from patchwrap import InputConstraints, PatchWrapper
from patchwrap.cache import ToleranceCache
from patchwrap.cameras import Fisheye, Mei
from patchwrap.merging.geometry import merge_geometry
from patchwrap.merging.merge import merge_patches
from patchwrap.planning.plan import _plan_layout
from patchwrap.run import predict_patches
from patchwrap.sampling.extract import extract_patch_batch
from patchwrap.sampling.geometry import sampling_geometry
from patchwrap.sampling.geometry_cache import GEOMETRY_CACHE

KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
SIZE = (375, 1242)


def _textured(size: tuple[int, int], seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand((3, *size), generator=g)


def _scene_model(images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """A deterministic model: depth from the colour, the patch focal and the column in the patch, so overlapping
    patches disagree a little (a nonzero spread) even where they crop the same pixels."""
    column = torch.arange(images.shape[-1], dtype=images.dtype) / images.shape[-1]
    return (1.0 + 10.0 * images[:, 0] + images[:, 1] * images[:, 2] + 0.1 * column) * (K[:, 0, 0] / 700.0).view(-1, 1, 1)


def _fisheye() -> Fisheye:
    return Fisheye(fx=180.0, fy=180.0, cx=255.5, cy=191.5, k1=0.02, k2=-0.01, k3=0.0, k4=0.0,
                   width=512, height=384, max_angle=np.deg2rad(95))


def _snapshot(geometry) -> list[torch.Tensor]:
    out = [geometry.valid.clone()] if hasattr(geometry, "valid") else []
    if getattr(geometry, "grid", None) is not None:
        out.append(geometry.grid.clone())
    for f in getattr(geometry, "footprints", ()):
        if f is not None:
            out += [f.weight.clone()] + [t.clone() for t in (f.index, f.factor) if t is not None]
    return out


@pytest.mark.parametrize("method", ["warp", "crop"])
def test_cached_and_uncached_predictions_are_bitwise_identical(method):
    image = _textured(SIZE)
    wrapper = PatchWrapper(_scene_model, method=method, patch_size=(288, 448) if method == "warp" else (375, 448),
                           focal=721.5377 if method == "warp" else None, constraints=InputConstraints())
    GEOMETRY_CACHE.clear()
    first = wrapper.predict(image, KITTI_K)  # builds and stores the geometry
    second = wrapper.predict(image, KITTI_K)  # reads it back
    layout = wrapper.plan(SIZE, KITTI_K)
    uncached = predict_patches(wrapper._call, image[None], [layout], constraints=wrapper.constraints,
                               settings=wrapper.settings, device=torch.device("cpu"), cache=False)[0]
    for name in ("depth", "valid", "coverage", "spread"):
        a, b, c = getattr(first, name), getattr(second, name), getattr(uncached, name)
        assert torch.equal(a, b) and torch.equal(a, c), name
    assert bool(first.valid.any()) and float(first.spread.max()) > 0


def test_a_prediction_leaves_the_cached_geometry_untouched():
    camera = _fisheye()
    wrapper = PatchWrapper(_scene_model, constraints=InputConstraints(), patch_size=(160, 224))
    image = _textured((384, 512), seed=1)
    wrapper.predict(image, camera)
    layout = wrapper.plan((384, 512), camera)
    sampling = sampling_geometry(layout)
    merging = merge_geometry(layout, depth_kind="distance")
    before = _snapshot(sampling) + _snapshot(merging)
    wrapper.predict(_textured((384, 512), seed=2), camera)
    after = _snapshot(sampling_geometry(layout)) + _snapshot(merge_geometry(layout, depth_kind="distance"))
    assert sampling_geometry(layout) is sampling
    assert len(before) == len(after) > 3
    assert all(torch.equal(a, b) for a, b in zip(before, after))


def test_extract_and_merge_agree_with_and_without_the_cache():
    layout = _plan_layout(SIZE, KITTI_K, constraints=InputConstraints(), method="warp", patch_size=(288, 448),
                          focal=600.0)
    image = _textured(SIZE, seed=3)
    cached = extract_patch_batch(image[None], [layout], fill=(0.5, 0.25, 0.0))
    fresh = extract_patch_batch(image[None], [layout], fill=(0.5, 0.25, 0.0), cache=False)
    assert torch.equal(cached.patches, fresh.patches) and torch.equal(cached.valid, fresh.valid)
    depths = _scene_model(cached.patches, layout.K_patches())
    conf = torch.rand(depths.shape, generator=torch.Generator().manual_seed(4))
    a = merge_patches(depths, layout, confidence=conf)
    b = merge_patches(depths, layout, confidence=conf, cache=False)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.spread, b.spread) and torch.equal(a.coverage, b.coverage)


def test_the_cache_key_follows_what_the_geometry_depends_on():
    c = InputConstraints()
    plan = lambda K, **kw: _plan_layout(SIZE, K, constraints=kw.pop("constraints", c), method="warp", **kw)  # noqa: E731
    base = plan(KITTI_K)
    g = merge_geometry(base)
    assert merge_geometry(base) is g
    noisy = KITTI_K.copy()
    noisy[0, 0] *= 1 + 1e-10  # float noise: the same camera
    assert merge_geometry(plan(noisy)) is g
    moved = KITTI_K.copy()
    moved[0, 2] += 3.0
    assert merge_geometry(plan(moved)) is not g
    other = plan(KITTI_K, constraints=InputConstraints(stride=64))
    assert other.patch_size != base.patch_size and merge_geometry(other) is not g
    assert merge_geometry(base, dtype=torch.float64) is not g
    assert merge_geometry(base, weight="uniform") is not g
    assert merge_geometry(base, depth_kind="distance") is not g
    assert sampling_geometry(base, dtype=torch.float64) is not sampling_geometry(base)
    fisheye = _fisheye()
    mei = Mei(fx=180.0, fy=180.0, cx=255.5, cy=191.5, xi=0.0, k1=0.0, k2=0.0, p1=0.0, p2=0.0, width=512, height=384)
    a = _plan_layout((384, 512), fisheye, constraints=c, method="warp", patch_size=(160, 224))
    b = _plan_layout((384, 512), mei, constraints=c, method="warp", patch_size=(160, 224))
    assert merge_geometry(a) is not merge_geometry(b)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_different_device_misses():
    layout = _plan_layout(SIZE, KITTI_K, constraints=InputConstraints(), method="warp")
    cpu, gpu = merge_geometry(layout), merge_geometry(layout, "cuda")
    assert gpu is not cpu and gpu.footprints[0].weight.is_cuda
    assert torch.equal(cpu.footprints[0].weight, gpu.footprints[0].weight.cpu())


def test_the_cache_is_bounded_by_entries_and_bytes():
    class Blob:
        def __init__(self, n: int) -> None:
            self.nbytes = n

    cache: ToleranceCache[Blob] = ToleranceCache(3, max_bytes=100)
    for i in range(5):
        cache.get(("k", i), (np.array([float(i)]),), lambda: Blob(10))
    assert len(cache) == 3
    cache.get(("big",), (), lambda: Blob(95))
    assert len(cache) == 1 and cache.nbytes == 95  # the newest stays, the rest leave to respect max_bytes
    cache.get(("huge",), (), lambda: Blob(500))
    assert len(cache) == 1 and cache.nbytes == 500
    for i in range(20):
        K = KITTI_K.copy()
        K[0, 0] += 10.0 * i
        merge_geometry(_plan_layout(SIZE, K, constraints=InputConstraints(), method="crop", patch_size=(375, 448)))
    assert len(GEOMETRY_CACHE) <= GEOMETRY_CACHE.maxsize


def test_a_batch_goes_through_one_pipeline_in_mixed_model_calls():
    calls = []

    def model(images, K):
        calls.append(images.shape[0])
        return _scene_model(images, K)

    images = torch.stack([_textured(SIZE, seed=s) for s in range(3)])
    wrapper = PatchWrapper(model, constraints=InputConstraints(), patch_size=(288, 448), focal=721.5377,
                           batch_size=2)
    batched = wrapper.predict(images, KITTI_K)
    n = len(batched.layout[0])
    assert calls == [2] * (3 * n // 2) + ([1] if 3 * n % 2 else [])  # patches of several images share calls
    calls.clear()
    for b in range(3):
        single = wrapper.predict(images[b], KITTI_K)
        assert torch.equal(single.depth, batched.depth[b]) and torch.equal(single.spread, batched.spread[b])


def test_masked_depth_is_counted_once_per_prediction():
    def holes(images, K):
        d = _scene_model(images, K)
        d[:, :10, :10] = float("nan")
        return d

    seen = []
    wrapper = PatchWrapper(holes, constraints=InputConstraints(), patch_size=(288, 448), focal=721.5377,
                           batch_size=1, invalid_depth="mask")
    layout = wrapper.plan(SIZE, KITTI_K)
    predict_patches(wrapper._call, _textured(SIZE)[None], [layout], constraints=wrapper.constraints,
                    settings=wrapper.settings, device=torch.device("cpu"), on_masked=seen.append)
    inside = sum(int(sampling_geometry(layout).valid[i, :10, :10].sum()) for i in range(len(layout)))
    assert seen == [inside] and inside > 0
    raising = PatchWrapper(holes, constraints=InputConstraints(), patch_size=(288, 448), focal=721.5377)
    with pytest.raises(ValueError, match="non-finite or non-positive depth"):
        raising.predict(_textured(SIZE), KITTI_K)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_cuda_prediction_synchronises_with_the_host_once():
    def model(images, K):
        return 1.0 + images[:, 0]

    wrapper = PatchWrapper(model, constraints=InputConstraints(), patch_size=(288, 448), focal=721.5377,
                           device="cuda", batch_size=1)
    image = torch.rand((3, *SIZE), device="cuda")
    wrapper.predict(image, KITTI_K)  # plans and builds the geometry
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            out = wrapper.predict(image, KITTI_K)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    syncs = [w for w in caught if "synchroniz" in str(w.message).lower()]
    assert len(syncs) == 1, [str(w.message) for w in syncs]
    assert out.depth.is_cuda and bool(out.valid.any())


def test_the_dominant_patch_is_the_nearest_centre_of_a_crop_row():
    from patchwrap.merging.geometry import dominant_patch

    layout = _plan_layout(SIZE, KITTI_K, constraints=InputConstraints(), method="crop", patch_size=(375, 448),
                          num_patches=4)
    dominant = dominant_patch(layout)
    centres = np.array([p.crop_offset[0] + (448 - 1) / 2 for p in layout.patches])
    x = np.arange(SIZE[1])
    nearest = np.abs(x[:, None] - centres[None]).argmin(1)  # equal-height crops: the weight falls with |x - centre|
    row = dominant[100].numpy()
    tie = np.isclose(np.ptp(np.sort(np.abs(x[:, None] - centres[None]), 1)[:, :2], axis=1), 0)
    assert (row[~tie] == nearest[~tie]).all() and (row >= 0).all()
