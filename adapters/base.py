"""The adapter contract: what a depth model family needs to run inside PatchWrapper and to train.

An adapter owns the family's normalisation, input layout, call convention and output conversion.
It never resizes, pads or rescales depth: the core does those, once, from ``constraints``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional, Union

import torch

from patchwrap.constraints import InputConstraints

from .checkpoint import CheckpointReport, load_into

__all__ = ["DepthAdapter", "TrainOutput"]


@dataclass
class TrainOutput:
    """``depth`` (b, h, w) metric z-depth of the patch camera, with gradients; ``confidence`` (b, h, w)
    where the family gives one; ``extras``: what the family's own loss needs (canonical depth and its
    scale, a GRU sequence of predictions, ...)."""

    depth: torch.Tensor
    confidence: Optional[torch.Tensor] = None
    extras: dict[str, Any] = field(default_factory=dict)


class DepthAdapter(torch.nn.Module):
    """Base class: wraps a user's model object (``self.model``) in the core model contract.

    ``forward(images, K)``: images (b, 3, h, w) RGB in [0, 1], K (b, 3, 3) float32 patch intrinsics
    of the network input; returns (b, h, w) metric z-depth or a dict with ``depth`` and
    ``confidence``. Subclasses set ``encoder_prefixes`` (parameter-name prefixes of the encoder, for
    learning-rate groups) and the checkpoint layout (``checkpoint_wrappers``, ``checkpoint_strip``).
    """

    name: ClassVar[str] = ""
    encoder_prefixes: ClassVar[tuple[str, ...]] = ()
    checkpoint_wrappers: ClassVar[tuple[str, ...]] = ("model_state_dict", "state_dict", "model")
    checkpoint_strip: ClassVar[tuple[str, ...]] = ("module.",)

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
        """Metric depth with gradients, plus what the family's loss needs."""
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
