"""patchwrap.evals.reproduce: the world splits, the bundled-weights export and the tables."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_model

from patchwrap.evals.reproduce import bundle, small_net, table_markdown, world_split


def test_world_splits_are_disjoint_and_sized():
    train, val, test = (world_split("wide", s, count=5) for s in ("train", "val", "test"))
    seeds = [set(ds.seeds) for ds in (train, val, test)]
    assert all(len(s) == 5 for s in seeds)
    assert not (seeds[0] & seeds[1] or seeds[0] & seeds[2] or seeds[1] & seeds[2])
    with pytest.raises(ValueError, match="split"):
        world_split("wide", "holdout")


def test_bundle_stores_float16_that_loads_back(tmp_path):
    torch.manual_seed(0)
    net = small_net()
    with torch.no_grad():
        net.focal.fill_(358.5)
    save_model(net, str(tmp_path / "run.safetensors"))
    out = bundle(tmp_path / "run.safetensors", tmp_path / "demo.safetensors")
    half = load_file(str(out))
    assert half["head.weight"].dtype == torch.float16 and half["focal"].dtype == torch.float32
    assert out.stat().st_size < 0.6 * (tmp_path / "run.safetensors").stat().st_size
    again = small_net()
    again.load_state_dict(half)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        np.testing.assert_allclose(again(x).numpy(), net.eval()(x).numpy(), rtol=5e-2)
    with pytest.raises(RuntimeError):
        bundle(_other_net(tmp_path), tmp_path / "x.safetensors")


def _other_net(tmp_path):
    from patchwrap.adapters.baseline import BaselineDepthNet

    save_model(BaselineDepthNet("resnet18"), str(tmp_path / "other.safetensors"))
    return tmp_path / "other.safetensors"


def test_tables_have_one_row_per_preset_and_method():
    regions = {k: {"abs_rel": 0.1 * i, "sq_rel": 0.2, "rmse": 3.0, "rmse_log": 0.2, "silog": 20.0, "d1": 0.9, "d2": 0.95,
                   "d3": 0.99, "pixels": 1000} for i, k in enumerate(("all", "left", "centre", "right"), 1)}
    summary = {"common": {"full": regions, "crop": regions, "warp": regions}}
    text = table_markdown([("kitti", summary), ("wide", summary)])
    table1, table2 = text.split("\n\n")
    assert len(table1.splitlines()) == 2 + 6 and len(table2.splitlines()) == 2 + 6
    assert "| wide | warp | 0.1000 |" in table1 and "0.2000 / 0.9000 | 0.3000 / 0.9000 | 0.4000 / 0.9000" in table2
