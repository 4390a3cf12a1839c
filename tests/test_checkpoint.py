"""Local checkpoint files: formats, wrapper keys, prefixes, strictness and the mismatch report."""

from __future__ import annotations

import argparse

import pytest
import torch
from safetensors.torch import save_file

from patchwrap.model.adapter import CallableAdapter
from patchwrap.model.checkpoint import load_into, read_state_dict


def net() -> torch.nn.Module:
    return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.ReLU(), torch.nn.Conv2d(4, 1, 1))


@pytest.mark.parametrize("layout", ["plain", "model_state_dict", "model", "state_dict", "module_prefix"])
@pytest.mark.parametrize("suffix", [".pth", ".pt", ".ckpt"])
def test_round_trip_through_every_wrapper_layout(tmp_path, layout, suffix):
    src, dst = net(), net()
    state = src.state_dict()
    if layout == "module_prefix":
        payload = {"model": {f"module.{k}": v for k, v in state.items()}, "optimizer": {"lr": 1e-4}}
    elif layout == "plain":
        payload = state
    else:
        payload = {layout: state, "epoch": 3}
    path = tmp_path / f"ckpt{suffix}"
    torch.save(payload, path)
    report = CallableAdapter(dst).load_checkpoint(path)
    assert report.ok and report.loaded == len(state)
    x = torch.rand(1, 3, 8, 8)
    assert torch.equal(src(x), dst(x))


def test_safetensors(tmp_path):
    src, dst = net(), net()
    save_file(src.state_dict(), str(tmp_path / "w.safetensors"))
    assert load_into(dst, tmp_path / "w.safetensors").ok
    assert all(torch.equal(a, b) for a, b in zip(src.state_dict().values(), dst.state_dict().values()))


def test_mismatch_report_names_every_kind_of_problem(tmp_path):
    state = net().state_dict()
    state["extra.weight"] = torch.zeros(2)
    del state["2.bias"]
    state["0.weight"] = torch.zeros(5, 3, 3, 3)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ValueError) as err:
        load_into(net(), tmp_path / "bad.pth")
    text = str(err.value)
    assert "1 missing from the checkpoint: 2.bias" in text
    assert "1 unexpected in the checkpoint: extra.weight" in text
    assert "0.weight (5, 3, 3, 3) vs model (4, 3, 3, 3)" in text
    report = load_into(net(), tmp_path / "bad.pth", strict=False)
    assert not report.ok and report.loaded == 2  # 0.bias and 2.weight


@pytest.mark.parametrize("name", ["YvanYin/metric3d_vit_small", "https://example.org/w.pth", "hf://org/model"])
def test_hub_names_and_urls_are_refused(name):
    with pytest.raises(ValueError, match="local file"):
        read_state_dict(name)


def test_missing_local_file():
    with pytest.raises(ValueError, match="does not exist"):
        read_state_dict("checkpoints/missing.pth")


def test_pickled_objects_need_explicit_trust(tmp_path):
    torch.save({"model": net().state_dict(), "args": argparse.Namespace(lr=1)}, tmp_path / "c.pth")
    with pytest.raises(ValueError, match="weights_only=False"):
        read_state_dict(tmp_path / "c.pth")
    assert "0.weight" in read_state_dict(tmp_path / "c.pth", weights_only=False)


def test_a_file_without_tensors_is_refused(tmp_path):
    torch.save({"epoch": 3}, tmp_path / "c.pth")
    with pytest.raises(ValueError, match="no state dict"):
        read_state_dict(tmp_path / "c.pth")


def test_safetensors_of_a_model_with_a_shared_module_load_strictly(tmp_path):
    """A module registered under two names (Metric3D's ResidualBlock puts ``norm3`` in ``downsample`` too):
    ``save_model`` keeps one name per storage and records the other in the metadata."""
    from safetensors.torch import save_model

    class Block(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 4, 1)
            self.norm3 = torch.nn.BatchNorm2d(4)
            self.downsample = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), self.norm3)

    torch.manual_seed(0)
    src = Block()
    with torch.no_grad():
        src.norm3.weight.uniform_(0.5, 2.0)
    save_model(src, str(tmp_path / "b.safetensors"), metadata={"patchwrap.focal": "721.5"})
    dst = Block()
    report = load_into(dst, tmp_path / "b.safetensors")
    assert report.ok, str(report)
    for k, v in src.state_dict().items():
        torch.testing.assert_close(dst.state_dict()[k], v, rtol=0, atol=0)


@pytest.mark.parametrize("name, content", [("notes.pth", b"just some text\n"), ("empty.pth", b""),
                                           ("notes.safetensors", b"hello\n"), ("empty.safetensors", b""),
                                           ("tiny.pt", b"\n")])
def test_a_file_that_is_no_checkpoint_is_named_as_such(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"not a checkpoint \(\.pth/\.safetensors\) file: .*" + name):
        read_state_dict(path)


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_a_truncated_checkpoint_says_so(tmp_path, suffix):
    whole = tmp_path / f"whole{suffix}"
    if suffix == ".safetensors":
        save_file({k: v.contiguous() for k, v in net().state_dict().items()}, str(whole))
    else:
        torch.save(net().state_dict(), whole)
    data = whole.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated") as info:
        read_state_dict(cut)
    assert "weights_only" not in str(info.value)  # a damaged file is no question of trust


def test_trust_advice_names_what_python_callers_can_pass(tmp_path):
    torch.save({"model": net().state_dict(), "args": argparse.Namespace(lr=1)}, tmp_path / "c.pth")
    with pytest.raises(ValueError, match="from Python, pass weights_only=False"):
        read_state_dict(tmp_path / "c.pth")
