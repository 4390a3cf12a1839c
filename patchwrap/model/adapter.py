"""The adapter contract: what a depth model family needs to run inside PatchWrapper and to train.

An adapter owns the family's normalisation, input layout, call convention and output conversion.
It never resizes, pads or rescales depth: the core does those, once, from ``constraints``
(``patchwrap.model.model_input``), at inference and in training alike. The family adapters
(``patchwrap.adapters``) build on this module; it depends on nothing above the core.
"""

from __future__ import annotations

import inspect
import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional, Union

import torch

from .checkpoint import CheckpointReport, load_into
from .constraints import InputConstraints
from .registry import builtin_name

__all__ = ["DepthAdapter", "TrainOutput", "CallableAdapter", "as_patch_model", "model_device", "model_dtype", "PatchModel"]

PatchModel = Callable[[torch.Tensor, torch.Tensor], Any]


def model_device(model: Any, default: Union[str, torch.device, None] = "cpu") -> Optional[torch.device]:
    """The device of a module's first parameter (else first buffer); ``default`` for anything else."""
    if isinstance(model, torch.nn.Module):
        for t in model.parameters():
            return t.device
        for t in model.buffers():
            return t.device
    return None if default is None else torch.device(default)


def model_dtype(model: Any) -> torch.dtype:
    """The floating dtype of a module's first floating parameter (else buffer); float32 for anything else."""
    if isinstance(model, torch.nn.Module):
        for t in itertools.chain(model.parameters(), model.buffers()):
            if t.is_floating_point():
                return t.dtype
    return torch.float32


def as_patch_model(model: Callable) -> PatchModel:
    """The model as ``f(images, K_patches)``: a callable taking one argument gets images only."""
    target = model.forward if isinstance(model, torch.nn.Module) else model
    try:
        params = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):
        return model
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if any(p.kind == p.VAR_POSITIONAL for p in params) or len(positional) >= 2:
        return model
    return lambda images, K: model(images)


@dataclass
class TrainOutput:
    """What ``forward_train`` returns, with gradients, for a network input of (b, 3, H_in, W_in).

    ``depth`` (b, H_in, W_in): the network's depth output as ``forward`` returns it, in the form its
    ``constraints`` describe: metric z-depth of the input camera, canonical-space depth
    (``canonical_focal``), inverse depth (``output="inverse"``), or of another size covering the same
    view (``output_resize``); the core turns it into metric depth, as at inference.
    ``confidence`` (b, H_in, W_in) where the family gives one;
    ``extras``: what the family's own loss needs (a GRU sequence of canonical predictions, normals, ...).
    """

    depth: torch.Tensor
    confidence: Optional[torch.Tensor] = None
    extras: dict[str, Any] = field(default_factory=dict)


class DepthAdapter(torch.nn.Module):
    """Base class: wraps a user's model object (``self.model``) in the core model contract.

    ``forward(images, K)``: images (b, 3, h, w) RGB in [0, 1], K (b, 3, 3) float32 intrinsics of the
    network input; returns (b, h, w) depth (metric, or canonical when ``constraints.canonical_focal``
    is set) or a dict with ``depth`` and ``confidence``. ``constraints`` is read every time a layout
    is planned, so an adapter may derive it from its model's state (a training focal in a buffer).
    Subclasses set ``encoder_prefixes`` (parameter-name prefixes of the encoder, for learning-rate
    groups) and the checkpoint layout (``checkpoint_wrappers``, ``checkpoint_strip``). ``name`` is the
    registry's: patchwrap's own adapters take it from ``BUILTIN_ADAPTERS`` when their class is created.
    """

    name: ClassVar[str] = ""
    encoder_prefixes: ClassVar[tuple[str, ...]] = ()
    checkpoint_wrappers: ClassVar[tuple[str, ...]] = ("model_state_dict", "state_dict", "model")
    checkpoint_strip: ClassVar[tuple[str, ...]] = ("module.",)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = builtin_name(cls)
        if name is not None:
            cls.name = name

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None) -> None:
        super().__init__()
        if not callable(model):
            raise TypeError(f"model must be callable (the family's model object), got {type(model).__name__}")
        if constraints is not None and not isinstance(constraints, InputConstraints):
            raise TypeError(f"constraints must be an InputConstraints, got {type(constraints).__name__}")
        self.model = model
        self._constraints = constraints

    @property
    def constraints(self) -> InputConstraints:
        """What PatchWrapper plans with; the family's defaults unless given."""
        return self._constraints if self._constraints is not None else self.default_constraints()

    def default_constraints(self) -> InputConstraints:
        return InputConstraints()

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> Union[torch.Tensor, dict[str, torch.Tensor]]:
        out = self.forward_train(images, K)
        if out.confidence is None:
            return out.depth
        return {"depth": out.depth, "confidence": out.confidence}

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        """The network's depth with gradients (see ``TrainOutput``), plus what the family's loss needs."""
        raise NotImplementedError

    def _named_model_parameters(self) -> Iterator[tuple[str, torch.nn.Parameter]]:
        if isinstance(self.model, torch.nn.Module):
            yield from self.model.named_parameters()

    def encoder_parameters(self) -> list[torch.nn.Parameter]:
        """Parameters whose names start with one of ``encoder_prefixes`` (lower learning rate)."""
        return [p for n, p in self._named_model_parameters() if n.startswith(self.encoder_prefixes)]

    def decoder_parameters(self) -> list[torch.nn.Parameter]:
        """Every other parameter of the model."""
        return [p for n, p in self._named_model_parameters() if not n.startswith(self.encoder_prefixes)]

    def load_checkpoint(self, path: Any, strict: bool = True, **read_options: Any) -> CheckpointReport:
        """Load a local checkpoint into the wrapped model with this family's wrapper keys and prefixes."""
        if not isinstance(self.model, torch.nn.Module):
            raise TypeError(f"{type(self).__name__}: the wrapped model is not a torch.nn.Module; nothing to load into")
        read_options.setdefault("wrappers", self.checkpoint_wrappers)
        read_options.setdefault("strip_prefixes", self.checkpoint_strip)
        return load_into(self.model, path, strict=strict, **read_options)

    def extra_repr(self) -> str:
        return f"constraints={self.constraints!r}"


class CallableAdapter(DepthAdapter):
    """A user's ``f(images, K) -> depth`` (or ``f(images)``) with user-given ``constraints``.

    The model gets images (b, 3, h, w) RGB in [0, 1] and, if it takes two arguments, the patch K;
    it must return z-depth (b, h, w) / (b, 1, h, w) or a dict with ``depth`` (and ``confidence``),
    metric unless ``constraints.canonical_focal`` says it is canonical. This is what
    ``PatchWrapper(model)`` does for a bare callable.
    """

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None) -> None:
        super().__init__(model, constraints)
        self._call = as_patch_model(model)

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> Any:
        return self._call(images, K)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        out = self._call(images, K)
        if isinstance(out, dict):
            depth, conf = out["depth"], out.get("confidence")
        else:
            depth, conf = out, None
        if depth.ndim == 4:
            depth = depth[:, 0]
        if conf is not None and conf.ndim == 4:
            conf = conf[:, 0]
        return TrainOutput(depth, conf)
