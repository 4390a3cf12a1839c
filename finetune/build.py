"""The pieces a run is built from, each from its config section: data, adapter, patches, optimiser, schedule.

A missing file or folder is a ``ConfigError`` naming the config key and the absolute path tried; an
option that cannot work (a patch size the network would resize, a model with nothing to train) is one
too, before the first step.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from torch import nn

from patchwrap.cameras.intrinsics import Intrinsics
from patchwrap.model.adapter import DepthAdapter
from patchwrap.model.model_input import plan_model_input
from patchwrap.model.registry import get_adapter, import_object
from patchwrap.planning.plan import plan_layout

from .config import ConfigError, DatasetConfig, OptimizerConfig, TrainConfig
from .data import PatchDataset
from .schedules import lr_factor

__all__ = ["build_dataset", "Subset", "build_adapter", "trainable_adapter", "training_patches", "mark_training_focal",
           "build_optimizer", "count_steps", "build_schedule", "item_camera", "item_focal"]


def _require(path: Path, what: str, folder: bool = False) -> None:
    """A ``ConfigError`` naming the config key and the absolute path tried when ``path`` is not there."""
    ok = path.is_dir() if folder else path.is_file()
    if not ok:
        raise ConfigError(f"{what}: no {'folder' if folder else 'file'} {Path(path).absolute()} (relative paths in a "
                          "config file are relative to its folder; in a dict, to the working directory)")


def build_dataset(cfg: DatasetConfig, where: str = "data") -> Sequence[dict[str, Any]]:
    """The data set a config section names (an ``patchwrap.evals.datasets`` reader or a factory's), subset by
    ``indices``; a missing file or folder is a ``ConfigError`` that names ``where`` (the key) and the absolute path."""
    from patchwrap.evals import datasets as d

    if cfg.kind == "manifest":
        _require(cfg.path / "manifest.json", f"{where}.path")
    elif cfg.kind == "kitti_eigen":
        _require(cfg.raw_root, f"{where}.raw_root", folder=True)
        _require(cfg.depth_root, f"{where}.depth_root", folder=True)
        _require(cfg.split_file, f"{where}.split_file")
    elif cfg.kind in ("nyu", "cityscapes"):
        _require(cfg.root, f"{where}.root", folder=True)
        if cfg.kind == "nyu" and cfg.split_file is not None:
            _require(cfg.split_file, f"{where}.split_file")
    if cfg.kind == "manifest":
        ds = d.ManifestDataset(cfg.path)
    elif cfg.kind == "kitti_eigen":
        ds = d.KITTIEigen(cfg.raw_root, cfg.depth_root, cfg.split_file)
    elif cfg.kind == "nyu":
        ds = d.NYUv2(cfg.root, cfg.split_file)
    elif cfg.kind == "cityscapes":
        ds = d.Cityscapes(cfg.root, cfg.split)
    else:
        factory = import_object(cfg.factory, "data factory")
        ds = factory(**cfg.kwargs)
    if cfg.indices is not None:
        bad = [i for i in cfg.indices if i >= len(ds)]
        if bad:
            raise ConfigError(f"{where}.indices {bad} out of range for a data set of {len(ds)} items")
        ds = Subset(ds, cfg.indices)
    return ds


class Subset:
    """The items ``indices`` of ``base``, in that order."""

    def __init__(self, base: Sequence[dict[str, Any]], indices: Sequence[int]) -> None:
        self.base, self.indices = base, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.base[self.indices[i]]


def build_adapter(cfg: TrainConfig) -> DepthAdapter:
    """The family model built by ``model.factory`` inside its registered adapter, checkpoint loaded."""
    m = cfg.model
    factory = import_object(m.factory, "model.factory")
    if not callable(factory):
        raise ConfigError(f"model.factory {m.factory!r} is not callable")
    model = factory(**m.kwargs)
    adapter_cls = get_adapter(m.adapter)
    options = dict(m.options)
    if m.constraints is not None:
        options["constraints"] = m.constraints
    try:
        adapter = adapter_cls(model, **options)
    except TypeError as exc:
        raise ConfigError(f"model.options do not fit adapter {m.adapter!r}: {exc}") from None
    if not isinstance(adapter, DepthAdapter):
        raise ConfigError(f"adapter {m.adapter!r} is not a DepthAdapter (it has no forward_train to train with)")
    if m.encoder_prefixes is not None:
        adapter.encoder_prefixes = tuple(m.encoder_prefixes)
    if m.checkpoint is not None:
        _require(Path(m.checkpoint), "model.checkpoint")
        report = adapter.load_checkpoint(m.checkpoint, strict=m.strict_checkpoint)
        if not report.ok:
            warnings.warn(str(report), RuntimeWarning, stacklevel=2)
    return adapter


def trainable_adapter(cfg: TrainConfig, device: torch.device) -> DepthAdapter:
    """``build_adapter``'s adapter, its model (a ``torch.nn.Module``) on ``device``."""
    adapter = build_adapter(cfg)
    if not isinstance(adapter.model, nn.Module):
        raise ConfigError(f"model.factory {cfg.model.factory!r} built a {type(adapter.model).__name__}, not a "
                          "torch.nn.Module: there are no parameters to train")
    adapter.model.to(device)
    return adapter


def item_camera(item: dict[str, Any]) -> Any:
    """What an item is seen by: its pinhole ``"K"`` when it has one and no other camera, else its ``"camera"``
    (any ``patchwrap.cameras`` camera, or its dict)."""
    from patchwrap.cameras import as_camera

    camera = item.get("camera")
    if camera is not None:
        camera = as_camera(camera, np.asarray(item["image"]).shape[:2], "camera")
    if camera is None or (camera.is_pinhole and "K" in item):
        return item["K"]
    return camera


def item_focal(item: dict[str, Any]) -> float:
    """The focal warp patches of an item default to (``PatchDataset``): fy of a K, else the camera's
    ``focal_per_radian`` (fy of a pinhole)."""
    camera = item_camera(item)
    if hasattr(camera, "focal_per_radian"):
        return float(camera.focal_per_radian)
    return Intrinsics.from_matrix(camera).fy


def _resolve_patches(cfg: TrainConfig, adapter: DepthAdapter, dataset) -> tuple[Optional[tuple[int, int]], Optional[float]]:
    """The patch size and focal ``cfg.patches`` and the adapter's constraints give (None, None for method full)."""
    p = cfg.patches
    c = adapter.constraints
    if p.method == "full":
        if p.size is not None or p.focal is not None:
            raise ConfigError("patches.size and patches.focal do not apply to method 'full' (the whole image is fed)")
        return None, None
    focal = p.focal
    if p.method == "warp" and c.render_focal is not None:
        if focal is not None and abs(focal / c.render_focal - 1) > 1e-6:
            raise ConfigError(f"patches.focal {focal} differs from the focal the adapter's model must see "
                              f"({c.render_focal}): its metric depth belongs to that focal")
        focal = c.render_focal
    if p.method == "crop" and p.focal is not None:
        raise ConfigError("patches.focal needs method 'warp' (a crop keeps the image focal)")
    size = p.size
    if size is None:
        item = dataset[0]
        image = np.asarray(item["image"])
        layout = plan_layout(image.shape[:2], item_camera(item), constraints=c, method=p.method, focal=focal,
                             padding=p.padding, rotation=p.rotation, down=p.down)
        size = layout.patch_size
        focal = layout.focal if p.method == "warp" else None
    tf = plan_model_input(tuple(size), c)
    if tf.resized != tuple(size) and c.render_focal is not None:
        raise ConfigError(f"patches.size {tuple(size)} would be resized to {tf.resized} before the network, changing "
                          f"the focal it sees (render_focal {c.render_focal}); pick a size the constraints accept: "
                          f"{'; '.join(c.size_violations(tuple(size)))}")
    return (int(size[0]), int(size[1])), focal


def training_patches(cfg: TrainConfig, adapter: DepthAdapter, train_set: Sequence[dict[str, Any]]
                     ) -> tuple[PatchDataset, tuple[int, int], Optional[float]]:
    """The training patches as ``cfg.patches`` says, their size (the image's for method ``full``) and focal."""
    size, focal = _resolve_patches(cfg, adapter, train_set)
    p = cfg.patches
    patches = PatchDataset(train_set, method=p.method, patch_size=size, focal=focal, patches_per_image=p.patches_per_image,
                           padding=p.padding, rotation=p.rotation, down=p.down, augment=p.augment,
                           flip_probability=p.flip_probability,
                           max_roll_deg=p.max_roll_deg, jitter=p.jitter, fill=adapter.constraints.pad_value, seed=cfg.seed)
    if size is None:
        h, w = np.asarray(train_set[0]["image"]).shape[:2]
        size = (int(h), int(w))
    return patches, size, focal


def mark_training_focal(model: Any, focal: Optional[float]) -> None:
    """A camera-less net that keeps its training focal as a ``focal`` buffer (``patchwrap.adapters.baseline``) gets it."""
    buf = getattr(model, "focal", None)
    if focal is not None and isinstance(buf, torch.Tensor) and buf.numel() == 1 and buf.dtype.is_floating_point:
        with torch.no_grad():
            buf.fill_(float(focal))


def build_optimizer(adapter: DepthAdapter, o: OptimizerConfig) -> torch.optim.Optimizer:
    """Adam, AdamW or SGD over an encoder group (``lr_encoder``; none when frozen) and a decoder group."""
    enc, dec = adapter.encoder_parameters(), adapter.decoder_parameters()
    if o.freeze_encoder:
        for q in enc:
            q.requires_grad_(False)
    groups = [{"params": [q for q in dec if q.requires_grad], "lr": o.lr_decoder, "name": "decoder"}]
    if enc and not o.freeze_encoder:
        groups.insert(0, {"params": enc, "lr": o.lr_encoder, "name": "encoder"})
    if not any(g["params"] for g in groups):
        raise ConfigError("the model has no trainable parameter (check model.encoder_prefixes and "
                          "optimizer.freeze_encoder)")
    if o.name == "sgd":
        return torch.optim.SGD(groups, momentum=o.momentum, weight_decay=o.weight_decay)
    opt_cls = torch.optim.AdamW if o.name == "adamw" else torch.optim.Adam
    return opt_cls(groups, betas=o.betas, eps=o.eps, weight_decay=o.weight_decay)


def count_steps(cfg: TrainConfig, per_process: int, n_patches: int, n_images: int, world: int) -> tuple[int, int]:
    """(optimiser steps per epoch, optimiser steps of the run) when each process sees ``per_process`` patches an epoch."""
    steps_per_epoch = per_process // cfg.batch_size // cfg.accumulate
    if steps_per_epoch < 1:
        raise ConfigError(f"an epoch has {n_patches} patches ({n_images} images x {cfg.patches.patches_per_image}) for "
                          f"{world} process(es): fewer than batch_size x accumulate = "
                          f"{cfg.batch_size * cfg.accumulate}; raise patches.patches_per_image or lower batch_size")
    total_steps = min(v for v in (cfg.steps, None if cfg.epochs is None else cfg.epochs * steps_per_epoch) if v is not None)
    return steps_per_epoch, total_steps


def build_schedule(cfg: TrainConfig, optimizer: torch.optim.Optimizer, total_steps: int, steps_per_epoch: int,
                   device: torch.device) -> tuple[torch.optim.lr_scheduler.LambdaLR, torch.amp.GradScaler]:
    """The learning-rate schedule (a factor per optimiser step) and the loss scaler (active under fp16 only)."""
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor(cfg.schedule, total_steps, steps_per_epoch))
    if cfg.precision == "fp16" and device.type != "cuda":
        raise ConfigError("precision 'fp16' needs a CUDA device; use 'bf16' on CPU")
    return scheduler, torch.amp.GradScaler(device.type, enabled=cfg.precision == "fp16")
