"""The fine-tuning configuration: one pydantic model, read from YAML or JSON, validated once.

Unknown keys and bad values fail with the key's dotted path (``optimizer.lr_encoder: Input should be
greater than 0``).

Paths: a config read from a file has its relative paths resolved against that file's folder, so a config
runs the same from any working directory (``resolve_paths``): ``out_dir``, ``model.checkpoint``, the data
sources' ``path``, ``root``, ``raw_root``, ``depth_root``, ``split_file``, and in ``model.kwargs`` and a
factory source's ``kwargs`` every string value whose key is ``path``, ``root``, ``dir``, ``file`` or ends in
``_path``, ``_root``, ``_dir`` or ``_file`` (``cache_dir`` for instance). ``~`` is expanded; absolute paths
stay. A dict or a ``TrainConfig`` given in Python keeps its paths as given: relative ones are relative to the
working directory, as everywhere in Python.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from patchwrap.model.constraints import InputConstraints

__all__ = [
    "TrainConfig",
    "ModelConfig",
    "DataConfig",
    "DatasetConfig",
    "PatchConfig",
    "LossConfig",
    "OptimizerConfig",
    "ScheduleConfig",
    "ValidationConfig",
    "ConfigError",
    "load_config",
    "resolve_paths",
]


class ConfigError(ValueError):
    """A fine-tuning configuration that cannot be used, with every problem listed by its key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, protected_namespaces=())


class ModelConfig(_Section):
    """The model: ``factory`` (``module:callable``, called with ``kwargs``) builds the family's model object;
    ``adapter`` (a registered name, see ``patchwrap adapters``) wraps it with ``options``; ``checkpoint`` is
    a local file loaded through the adapter; ``encoder_prefixes`` overrides the adapter's encoder names
    (for the encoder/decoder learning rates of a user's own model)."""

    factory: str
    kwargs: dict[str, Any] = {}
    adapter: str = "callable"
    options: dict[str, Any] = {}
    constraints: Optional[InputConstraints] = None
    checkpoint: Optional[Path] = None
    strict_checkpoint: bool = True
    encoder_prefixes: Optional[tuple[str, ...]] = None

    @field_validator("factory")
    @classmethod
    def _factory(cls, v: str) -> str:
        if ":" not in v or not all(v.split(":", 1)):
            raise ValueError(f"must be 'module:callable', e.g. patchwrap.adapters.baseline:BaselineDepthNet, got {v!r}")
        return v


class _DataSource(_Section):
    indices: Optional[list[Annotated[int, Field(ge=0)]]] = None


class ManifestData(_DataSource):
    """A folder with ``manifest.json`` (``patchwrap.evals.datasets.ManifestDataset``)."""

    kind: Literal["manifest"]
    path: Path


class KITTIEigenData(_DataSource):
    kind: Literal["kitti_eigen"]
    raw_root: Path
    depth_root: Path
    split_file: Path


class NYUData(_DataSource):
    kind: Literal["nyu"]
    root: Path
    split_file: Optional[Path] = None


class CityscapesData(_DataSource):
    kind: Literal["cityscapes"]
    root: Path
    split: str = "val"


class FactoryData(_DataSource):
    """Any data set object built by ``factory`` (``module:callable``) with ``kwargs``; its items must be
    ``{"image", "depth", "K", "name"}`` like the evaluation readers', or carry ``"camera"`` (any
    ``patchwrap.cameras`` camera or its dict) instead of ``"K"``, and optionally ``"depth_kind"``
    ("z" or "distance"; default the camera's own)."""

    kind: Literal["factory"]
    factory: str
    kwargs: dict[str, Any] = {}


DatasetConfig = Annotated[Union[ManifestData, KITTIEigenData, NYUData, CityscapesData, FactoryData],
                          Field(discriminator="kind")]


class DataConfig(_Section):
    train: DatasetConfig
    val: Optional[DatasetConfig] = None


class PatchConfig(_Section):
    """How training patches are drawn (``patchwrap.finetune.PatchDataset``); ``size`` and ``focal`` default to what
    ``PatchWrapper`` would plan for the first training image under the adapter's constraints."""

    method: Literal["warp", "crop", "full"] = "warp"
    size: Optional[tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]]] = None
    focal: Optional[float] = Field(None, gt=0, allow_inf_nan=False)
    patches_per_image: int = Field(4, ge=1)
    #: None: 0 for pinhole sources, ``patchwrap.options.DEFAULT_FOV_PADDING`` for warp patches of other cameras.
    padding: Optional[float] = Field(None, ge=0.0, lt=1.0)
    rotation: Literal["upright", "paper"] = "upright"
    #: The "down" direction of upright patches in the source camera frame (gravity, when the rig is not level).
    down: tuple[float, float, float] = (0.0, 1.0, 0.0)
    augment: bool = True
    flip_probability: float = Field(0.5, ge=0.0, le=1.0)
    max_roll_deg: float = Field(5.0, ge=0.0, lt=90.0)
    jitter: float = Field(0.1, ge=0.0, lt=1.0)


class LossConfig(_Section):
    """``auto`` picks the family's fine-tuning loss (docs/finetuning.md): ``canonical_l1`` for Metric3D,
    ``scale_invariant`` per image for UniDepth, ``depth_anything`` (lambda 0.5, no alpha) for Depth
    Anything V2, ``silog`` (alpha 10, lambda 0.85, the seed paper's) otherwise."""

    name: Literal["auto", "silog", "scale_invariant", "depth_anything", "canonical_l1"] = "auto"
    alpha: Optional[float] = Field(None, gt=0)
    lam: Optional[float] = Field(None, ge=0, le=1)
    per_image: Optional[bool] = None
    gamma: float = Field(0.9, gt=0, le=1)
    min_depth: float = Field(1e-3, gt=0)
    max_depth: float = Field(80.0, gt=0)

    @model_validator(mode="after")
    def _range(self) -> LossConfig:
        if self.min_depth >= self.max_depth:
            raise ValueError(f"min_depth {self.min_depth} must be below max_depth {self.max_depth}")
        return self


class OptimizerConfig(_Section):
    """Adam, AdamW or SGD (with ``momentum``) with one learning rate for the encoder and one for the rest
    (the seed paper: Adam, 1e-5 / 1e-4). ``freeze_encoder`` trains the decoder only (the encoder stays in
    eval mode, its statistics fixed); ``freeze_norm`` keeps every batch-norm layer in eval mode (running
    statistics fixed, as small batches would spoil them)."""

    name: Literal["adam", "adamw", "sgd"] = "adam"
    lr_encoder: float = Field(1e-5, gt=0)
    lr_decoder: float = Field(1e-4, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = Field(1e-8, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)
    freeze_encoder: bool = False
    freeze_norm: bool = False


class ScheduleConfig(_Section):
    """Learning-rate factor per optimiser step: ``step`` (x ``gamma`` every ``every_epochs`` epochs, the seed
    paper's 0.9 / 8), ``poly`` ((1 - t / T)^``power``, down to ``end_factor``, NeWCRFs/BTS), ``cosine`` (to
    ``end_factor``), ``constant``; each after ``warmup_steps`` of linear warm-up."""

    name: Literal["step", "poly", "cosine", "constant"] = "step"
    every_epochs: int = Field(8, ge=1)
    gamma: float = Field(0.9, gt=0, le=1)
    power: float = Field(0.9, gt=0)
    end_factor: float = Field(0.0, ge=0, le=1)
    warmup_steps: int = Field(0, ge=0)


class ValidationConfig(_Section):
    """Validation through ``PatchWrapper`` on the ``data.val`` set after every ``every_epochs`` epochs;
    ``metric`` (an ``patchwrap.evals.metrics`` key) picks the best checkpoint (lower is better, higher for d1-d3)."""

    every_epochs: int = Field(1, ge=1)
    method: Optional[Literal["warp", "crop", "full"]] = None
    metric: Literal["abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "log10", "d1", "d2", "d3"] = "abs_rel"
    min_depth: float = Field(1e-3, gt=0)
    max_depth: float = Field(80.0, gt=0)
    crop: Optional[Literal["garg", "eigen", "nyu_eigen", "kb"]] = None
    batch_size: int = Field(8, ge=1)
    max_images: Optional[int] = Field(None, ge=1)


class TrainConfig(_Section):
    """Everything a fine-tuning run needs. ``batch_size`` is per process (under ``torchrun`` the global
    batch is batch_size x processes x ``accumulate``); give ``epochs``, ``steps`` (optimiser steps) or
    both (whichever ends first)."""

    model: ModelConfig
    data: DataConfig
    out_dir: Path
    patches: PatchConfig = PatchConfig()
    loss: LossConfig = LossConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    schedule: ScheduleConfig = ScheduleConfig()
    validation: ValidationConfig = ValidationConfig()
    epochs: Optional[int] = Field(None, ge=1)
    steps: Optional[int] = Field(None, ge=1)
    batch_size: int = Field(4, ge=1)
    accumulate: int = Field(1, ge=1)
    clip_grad_norm: Optional[float] = Field(None, gt=0)
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"
    device: Optional[str] = None
    num_workers: int = Field(0, ge=0)
    seed: int = 0
    checkpoint_every: Optional[int] = Field(None, ge=1, description="optimiser steps between checkpoints")
    keep_checkpoints: int = Field(2, ge=1)
    log_every: int = Field(10, ge=1)
    progress: bool = True

    @model_validator(mode="after")
    def _length(self) -> TrainConfig:
        if self.epochs is None and self.steps is None:
            raise ValueError("give epochs, steps (optimiser steps) or both")
        if self.precision == "fp16" and self.device is not None and not self.device.startswith("cuda"):
            raise ValueError(f"precision 'fp16' needs a CUDA device (got device {self.device!r}); use 'bf16' on CPU")
        return self


def _format(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: {exc.error_count()} problem(s) in the fine-tuning config"]
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see patchwrap.finetune.config for the keys)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        lines.append(f"  {where}: {msg}")
    return "\n".join(lines)


_PATH_FIELDS = ("path", "root", "raw_root", "depth_root", "split_file")
_PATH_KWARG = re.compile(r"^(path|root|dir|file)$|_(path|root|dir|file)$")


def _resolve(p: Union[str, Path], base: Path) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else Path(os.path.normpath(base / q))


def _resolve_kwargs(kwargs: dict[str, Any], base: Path) -> dict[str, Any]:
    return {k: (str(_resolve(v, base)) if isinstance(v, str) and v and _PATH_KWARG.search(k) else v)
            for k, v in kwargs.items()}


def _resolve_source(src: Any, base: Path) -> Any:
    update: dict[str, Any] = {f: _resolve(getattr(src, f), base) for f in _PATH_FIELDS
                              if getattr(src, f, None) is not None}
    if isinstance(src, FactoryData):
        update["kwargs"] = _resolve_kwargs(src.kwargs, base)
    return src.model_copy(update=update)


def resolve_paths(cfg: TrainConfig, base: Union[str, Path]) -> TrainConfig:
    """``cfg`` with its relative paths (see the module docstring for which) joined to ``base`` (made absolute)."""
    base = Path(base).expanduser().absolute()
    m = cfg.model
    model = m.model_copy(update={"kwargs": _resolve_kwargs(m.kwargs, base),
                                 "checkpoint": None if m.checkpoint is None else _resolve(m.checkpoint, base)})
    d = cfg.data
    data = d.model_copy(update={"train": _resolve_source(d.train, base),
                                "val": None if d.val is None else _resolve_source(d.val, base)})
    return cfg.model_copy(update={"model": model, "data": data, "out_dir": _resolve(cfg.out_dir, base)})


def load_config(source: Union[str, Path, dict[str, Any], TrainConfig]) -> TrainConfig:
    """A ``TrainConfig`` from a YAML/JSON file (its relative paths resolved against the file's folder), a dict
    or a config (paths as given); ``ConfigError`` lists every problem."""
    if isinstance(source, TrainConfig):
        return source
    name = "config"
    base: Optional[Path] = None
    if isinstance(source, (str, Path)):
        path = Path(source).expanduser()
        if not path.is_file():
            raise ConfigError(f"no config file {path} (tried {path.absolute()})")
        base = path.absolute().parent
        text = path.read_text()
        name = str(path)
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text)
        except Exception as exc:  # the parser's own message says where
            raise ConfigError(f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'}: {exc}") from None
    else:
        data = source
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: the config must be a mapping of keys, got {type(data).__name__}")
    try:
        cfg = TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, name)) from None
    return cfg if base is None else resolve_paths(cfg, base)
