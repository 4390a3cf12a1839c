"""What every built-in adapter shares: registration, option routing in from_adapter, planning."""

from __future__ import annotations

import warnings

import numpy as np
import torch

from patchwrap import PatchWrapper
from patchwrap.model.registry import get_adapter, list_adapters, plugin_errors

BUILTINS = ("callable", "metric3d", "unidepth", "newcrfs", "dpt", "depth_anything_v2", "hf")
K = np.array([[200.0, 0.0, 191.5], [0.0, 200.0, 63.5], [0.0, 0.0, 1.0]])


class TinyNet(torch.nn.Module):
    """Positive (B, 1, H, W) depth from a 1x1 convolution, any input size."""

    max_depth = 80.0

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 1, 1)

    def forward(self, x):
        return torch.sigmoid(self.conv(x)) * self.max_depth + 0.1


def test_every_builtin_is_registered_and_loads():
    names = list_adapters()
    assert set(BUILTINS) <= set(names)
    assert not {n: e for n, e in plugin_errors().items() if n in BUILTINS}
    for name in BUILTINS:
        assert get_adapter(name).__module__.startswith(("patchwrap.adapters.", "patchwrap.model.adapter"))


def test_from_adapter_routes_a_shared_option_to_the_adapter():
    """``focal`` is the training focal of a camera-less family: the adapter takes it, the wrapper plans
    with the adapter's constraints, and method='full' (which refuses a wrapper focal) still works."""
    wrapper = PatchWrapper.from_adapter("newcrfs", TinyNet(), focal=190.0, method="full")
    assert wrapper.constraints.render_focal == 190.0
    assert wrapper.settings.focal is None
    pred = wrapper.predict(torch.rand(3, 128, 384), K)
    assert pred.valid.all()
    warp = PatchWrapper.from_adapter("newcrfs", TinyNet(), focal=190.0, patch_size=(96, 160))
    assert warp.plan((128, 384), K).focal == 190.0


def test_crop_warns_when_the_model_needs_another_focal():
    wrapper = PatchWrapper.from_adapter("newcrfs", TinyNet(), focal=300.0, method="crop", patch_size=(96, 160))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        wrapper.plan((128, 384), K)
    assert any("1.50 times off" in str(w.message) for w in caught)


def test_a_bare_callable_runs_through_the_callable_adapter():
    from patchwrap.model.adapter import CallableAdapter

    net = TinyNet()
    wrapper = PatchWrapper(net, patch_size=(96, 160))
    assert isinstance(wrapper.model, CallableAdapter) and wrapper.model.model is net
    from_registry = PatchWrapper.from_adapter("callable", net, patch_size=(96, 160))
    image = torch.rand(3, 128, 384)
    assert torch.equal(wrapper.predict(image, K).depth, from_registry.predict(image, K).depth)
