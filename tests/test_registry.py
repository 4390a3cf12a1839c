"""Adapter registry: decorator, discovery, and plugins through the ``patchwrap.adapters`` entry points."""

from __future__ import annotations

import textwrap
import warnings

import pytest
import torch

from patchwrap import InputConstraints, PatchWrapper
from patchwrap.model import registry
from patchwrap.model.registry import get_adapter, list_adapters, plugin_errors, register_adapter


@pytest.fixture
def clean_registry():
    """Run a test against the real registry, then put it back as it was."""
    saved = dict(registry._registry), dict(registry._entry_points), dict(registry._errors), registry._scanned
    yield
    registry._registry.clear()
    registry._registry.update(saved[0])
    registry._entry_points.clear()
    registry._entry_points.update(saved[1])
    registry._errors.clear()
    registry._errors.update(saved[2])
    registry._scanned = saved[3]


def make_plugin_distribution(root, modules: dict[str, str], entry_points: dict[str, str]) -> None:
    """A throwaway installed distribution: a dist-info folder with entry_points.txt, and its modules."""
    info = root / "toy_patchwrap_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-patchwrap-plugin\nVersion: 0.1\n")
    lines = ["[patchwrap.adapters]"] + [f"{k} = {v}" for k, v in entry_points.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    for name, source in modules.items():
        (root / f"{name}.py").write_text(textwrap.dedent(source))


TOY = """
    import torch
    from patchwrap.model.adapter import DepthAdapter, TrainOutput
    from patchwrap.model.constraints import InputConstraints

    class ToyAdapter(DepthAdapter):
        name = "toy"

        def __init__(self, model, constraints=None, depth=5.0):
            super().__init__(model, constraints)
            self.depth = depth

        def default_constraints(self):
            return InputConstraints(stride=16)

        def forward_train(self, images, K):
            b, _, h, w = images.shape
            return TrainOutput(torch.full((b, h, w), self.depth) + 0 * self.model(images).mean())
"""


def test_builtin_adapters_are_found_through_entry_points(clean_registry):
    names = list_adapters()
    assert "callable" in names
    from patchwrap.model.adapter import CallableAdapter

    assert get_adapter("callable") is CallableAdapter
    assert names.count("callable") == 1
    registry.reload_plugins()
    assert list_adapters().count("callable") == 1  # the decorator and the entry point agree: one entry


def test_third_party_plugin_is_discovered_and_usable(tmp_path, monkeypatch, clean_registry):
    make_plugin_distribution(
        tmp_path,
        {"toy_plugin": TOY, "broken_plugin": "raise ImportError('this plugin needs a missing package')\n"},
        {"toy": "toy_plugin:ToyAdapter", "broken": "broken_plugin:Nothing"},
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.reload_plugins()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        names = list_adapters()
    assert "toy" in names and "callable" in names and "broken" not in names
    assert "broken" in plugin_errors() and "missing package" in plugin_errors()["broken"]
    assert any("broken" in str(w.message) for w in caught)
    with pytest.raises(ValueError, match="failed to load"):
        get_adapter("broken")

    net = torch.nn.Conv2d(3, 1, 1)
    wrapper = PatchWrapper.from_adapter("toy", net, depth=3.0, method="crop", patch_size=(64, 96))
    assert wrapper.constraints == InputConstraints(stride=16)
    pred = wrapper.predict(torch.rand(3, 80, 240), [[100.0, 0, 119.5], [0, 100.0, 39.5], [0, 0, 1]])
    assert torch.allclose(pred.depth[pred.valid], torch.tensor(3.0))


def test_from_adapter_refuses_unknown_options(clean_registry):
    with pytest.raises(TypeError, match="unknown option"):
        PatchWrapper.from_adapter("callable", lambda x: x[:, 0] + 1, colour="red")


def test_unknown_adapter_lists_the_available_ones(clean_registry):
    with pytest.raises(ValueError, match="available: .*callable"):
        get_adapter("no_such_adapter")


def test_register_twice_same_object_is_harmless_other_object_raises(clean_registry):
    class A:
        pass

    class B:
        pass

    register_adapter("twice_test")(A)
    register_adapter("twice_test")(A)
    assert get_adapter("twice_test") is A
    with pytest.raises(ValueError, match="taken"):
        register_adapter("twice_test")(B)
    with pytest.raises(ValueError, match="identifier"):
        register_adapter("not a name")
