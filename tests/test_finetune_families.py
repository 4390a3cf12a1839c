"""Every family trains through ``patchwrap.finetune.train``: its adapter's ``forward_train``, its own loss, both
learning-rate groups updated, and weights that load back through the adapter.

The family models are the adapters' stand-ins (third-party code that cannot be installed in CI; they
reproduce the documented API, see the adapter tests) and, for ``hf``, the real ``transformers`` class.
"""

from __future__ import annotations

import json

import pytest
import torch
from conftest import SHARED_DATA, require_data
from safetensors.torch import load_file
from standins import FakeCamera
from torch import nn

from patchwrap.finetune import train
from patchwrap.model.registry import get_adapter, import_object


class TinyUserNet(nn.Module):
    """A user's own camera-aware network for the ``callable`` adapter: (images, K) -> (b, 1, h, w)."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.ReLU())
        self.decoder = nn.Conv2d(9, 1, 3, padding=1)

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        f = nn.functional.interpolate(self.encoder(images), size=images.shape[-2:], mode="bilinear", align_corners=False)
        focal = (K[:, 0, 0] / 1000.0).view(-1, 1, 1, 1).expand(-1, 1, *images.shape[-2:])
        return nn.functional.softplus(self.decoder(torch.cat([f, focal], 1))) + 1.0


FAMILIES = {
    # name: (factory, kwargs, adapter, options, patch size, loss kind chosen by "auto")
    "newcrfs": ("standins:make_model", {"family": "newcrfs"}, "newcrfs", {}, (96, 160), "silog"),
    "dpt": ("standins:make_model", {"family": "dpt"}, "dpt", {}, (96, 160), "silog"),
    "depth_anything_v2": ("standins:make_model", {"family": "depth_anything_v2"}, "depth_anything_v2",
                          {}, (98, 168), "depth_anything"),
    "metric3d": ("standins:StandInMetric3D", {}, "metric3d", {}, (112, 168), "canonical_l1"),
    "unidepth": ("standins:StandInUniDepth", {}, "unidepth", {"pinhole": FakeCamera}, (98, 168),
                 "scale_invariant"),
    "hf": ("standins:make_dpt", {}, "hf", {}, (96, 160), "silog"),
    "callable": ("test_finetune_families:TinyUserNet", {}, "callable", {}, (96, 160), "silog"),
}


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_trains_through_its_adapter(tmp_path, family):
    require_data("kitti_raw")
    factory, kwargs, adapter_name, options, size, loss_kind = FAMILIES[family]
    model_cfg = {"factory": factory, "kwargs": kwargs, "adapter": adapter_name, "options": options}
    if family == "unidepth":  # the stand-in's own 0.2-0.6 Mpx rule would make CI slow; the rest is the family's
        model_cfg["constraints"] = {"stride": 14, "camera_input": True}
    if family == "callable":
        model_cfg["encoder_prefixes"] = ["encoder."]
        model_cfg["constraints"] = {"stride": 2, "camera_input": True}
    cfg = {"model": model_cfg, "data": {"train": {"kind": "manifest", "path": str(SHARED_DATA / "kitti_raw"),
                                                  "indices": [0, 1]}},
           "patches": {"size": list(size), "patches_per_image": 2, "padding": 0.3},
           "optimizer": {"name": "adamw", "lr_encoder": 1e-4, "lr_decoder": 1e-3, "weight_decay": 0.01},
           "schedule": {"name": "cosine", "warmup_steps": 1}, "steps": 2, "batch_size": 2, "out_dir": str(tmp_path),
           "log_every": 1, "progress": False}
    weights = train(cfg)
    assert weights == tmp_path / "model.safetensors"
    written = json.loads((tmp_path / "config.json").read_text())
    assert written["loss"].startswith(f"TrainingLoss({loss_kind!r}")
    log = (tmp_path / "train_log.csv").read_text().splitlines()
    assert len(log) == 3 and all(float(row.split(",")[2]) == float(row.split(",")[2]) for row in log[1:])  # not NaN
    # the same factory and seed give the starting weights; both groups moved
    torch.manual_seed(0)
    start_model = import_object(factory)(**kwargs)
    start = start_model.state_dict()
    trained = load_file(str(weights))
    adapter = get_adapter(adapter_name)(start_model, **options)
    prefixes = ("encoder.",) if family == "callable" else adapter.encoder_prefixes
    moved = {k for k in trained if trained[k].is_floating_point() and not torch.equal(trained[k], start[k])}
    assert any(k.startswith(prefixes) for k in moved), f"no encoder tensor moved ({prefixes})"
    assert any(not k.startswith(prefixes) for k in moved), "no decoder tensor moved"
    assert adapter.load_checkpoint(weights).ok
