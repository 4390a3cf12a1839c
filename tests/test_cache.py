"""patchwrap.cache and the wrapper's layout cache: tolerant K keys, constraints in the key, threads."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from patchwrap import PatchWrapper
from patchwrap.adapters.baseline import BaselineAdapter, BaselineDepthNet
from patchwrap.cache import ToleranceCache
from patchwrap.model.registry import BUILTIN_ADAPTERS, get_adapter

K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
SIZE = (375, 1242)


def scaled(K: np.ndarray, factor: float) -> np.ndarray:
    """K with fx, fy, cx, cy multiplied by ``factor`` (the last row stays (0, 0, 1))."""
    out = K.copy()
    out[:2] *= factor
    return out


def test_float_noise_hits_and_a_real_change_misses():
    cache: ToleranceCache[int] = ToleranceCache(maxsize=4)
    builds = []

    def build(v):
        return lambda: builds.append(v) or v

    assert cache.get("a", [K], build(1)) == 1
    assert cache.get("a", [K * (1 + 1e-9)], build(2)) == 1
    assert cache.get("a", [K + 1e-6], build(3)) == 1
    assert cache.get("a", [K * (1 + 1e-5)], build(4)) == 4  # 7 mpx of focal: another camera
    assert cache.get("b", [K], build(5)) == 5  # the exact part differs
    assert builds == [1, 4, 5] and (cache.hits, cache.misses) == (2, 3)


def test_values_at_a_rounding_edge_share_one_entry():
    """Rounding into buckets would put these two in different buckets (721.5 rounds either way)."""
    cache: ToleranceCache[str] = ToleranceCache()
    a, b = K.copy(), K.copy()
    a[0, 0], b[0, 0] = 721.49999999995, 721.50000000005
    assert cache.get(0, [a], lambda: "first") == "first"
    assert cache.get(0, [b], lambda: "second") == "first"


def test_least_recently_used_leaves_first():
    cache: ToleranceCache[int] = ToleranceCache(maxsize=2)
    for i in range(3):
        cache.get(i, [K], lambda i=i: i)
    assert len(cache) == 2
    assert cache.get(0, [K], lambda: -1) == -1  # 0 was evicted
    with pytest.raises(ValueError, match="maxsize"):
        ToleranceCache(maxsize=0)


def run_threads(worker, n: int) -> list[Exception]:
    """Run ``worker(i)`` for i < n in n threads; the exceptions they raised (a thread's would not fail a test)."""
    errors: list[Exception] = []

    def guarded(i: int) -> None:
        try:
            worker(i)
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=guarded, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return errors


def test_threads_building_one_key_get_one_object():
    cache: ToleranceCache[object] = ToleranceCache(maxsize=3)
    start = threading.Barrier(8)
    got = []

    def slow_build() -> object:
        time.sleep(0.02)
        return object()

    def worker(seed: int) -> None:
        rng = np.random.default_rng(seed)
        start.wait()
        got.append(cache.get("same", [K], slow_build))
        start.wait()
        for _ in range(300):  # many keys on a small cache: evictions while others read
            cache.get(int(rng.integers(6)), [K * (1 + 0.01 * int(rng.integers(3)))], object)

    assert not run_threads(worker, 8)
    assert len(got) == 8 and all(g is got[0] for g in got)


def _baseline_wrapper(focal: float, **kw) -> PatchWrapper:
    torch.manual_seed(0)
    net = BaselineDepthNet("resnet10t", decoder_channels=(16, 16, 8, 8, 8), focal=focal)
    return PatchWrapper(BaselineAdapter(net), **kw)


def test_the_wrapper_plans_from_the_adapters_current_constraints():
    """A checkpoint that changes the baseline's saved focal changes the next plan (it was copied once)."""
    wrapper = _baseline_wrapper(721.5, patch_size=(192, 288))
    assert wrapper.plan(SIZE, K).focal == pytest.approx(721.5)
    wrapper.model.model.focal.fill_(500.0)  # what load_checkpoint of a run trained at f' = 500 does
    assert wrapper.constraints.render_focal == 500.0
    assert wrapper.plan(SIZE, K).focal == pytest.approx(500.0)
    fixed = PatchWrapper(wrapper.model, patch_size=(192, 288), constraints=wrapper.model.constraints.model_copy(
        update={"render_focal": 600.0}))
    assert fixed.plan(SIZE, K).focal == pytest.approx(600.0)  # given constraints win


def test_the_wrapper_cache_tolerates_float_noise_in_K():
    wrapper = _baseline_wrapper(721.5, patch_size=(192, 288))
    first = wrapper.plan(SIZE, K)
    assert wrapper.plan(SIZE, scaled(K, 1 + 1e-9)) is first
    assert wrapper.plan(SIZE, torch.as_tensor(K, dtype=torch.float64)) is first
    assert wrapper.plan(SIZE, scaled(K, 1.001)) is not first
    assert wrapper.plan((376, 1242), K) is not first


def test_concurrent_predictions_equal_sequential_ones():
    wrapper = _baseline_wrapper(200.0, patch_size=(64, 96), batch_size=2)
    Ks = [np.array([[200.0 * (1 + 0.05 * i), 0, 191.5], [0, 200.0 * (1 + 0.05 * i), 63.5], [0, 0, 1]]) for i in range(4)]
    images = [np.random.default_rng(i).integers(0, 255, (128, 384, 3), dtype=np.uint8) for i in range(4)]
    expected = [wrapper.predict(im, k).depth for im, k in zip(images, Ks)]
    fresh = _baseline_wrapper(200.0, patch_size=(64, 96), batch_size=2)
    results: dict[int, np.ndarray] = {}
    start = threading.Barrier(4)

    def worker(i: int) -> None:
        start.wait()
        for _ in range(2):
            results[i] = fresh.predict(images[i], Ks[i]).depth

    assert not run_threads(worker, 4)
    for i in range(4):
        np.testing.assert_allclose(results[i], expected[i], rtol=1e-5)


def test_the_registry_resolves_builtins_from_many_threads():
    start = threading.Barrier(6)
    found = []

    def worker(i: int) -> None:
        start.wait()
        found.append(tuple(get_adapter(n) for n in sorted(BUILTIN_ADAPTERS)))

    assert not run_threads(worker, 6) and len(set(found)) == 1
