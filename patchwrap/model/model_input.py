"""Fit patches to what a model accepts: resize and pad on the way in, undo both on the way out.

The only place in patchwrap that resizes, pads and rescales depth. Convention: resizing by
(sx, sy) = (w'/w, h'/h) moves K as fx' = sx fx, cx' = sx (cx + 0.5) - 0.5; padding by (top, left)
shifts c by (left, top). On the way out the network's output is interpolated to the input size where
the family's output has another size (``output_resize``), inverted for an inverse-depth output, cut
and resized back to the patch, multiplied by f_effective / canonical_focal once for a canonical-focal
model (f_effective: the x focal of the input the network saw), and clamped to ``depth_clamp``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .constraints import InputConstraints

__all__ = ["InputTransform", "plan_model_input"]


@dataclass(frozen=True)
class InputTransform:
    """How an (h, w) patch becomes the network's input: resize to ``resized``, pad to ``input_size``.

    ``pad`` = (top, left) of the resized patch inside the input.
    """

    patch_size: tuple[int, int]
    resized: tuple[int, int]
    input_size: tuple[int, int]
    pad: tuple[int, int]
    pad_value: tuple[float, float, float]
    canonical_focal: float | None
    output_resize: str | None = None
    inverse: tuple[float, float] | None = None
    depth_clamp: tuple[float, float] | None = None

    @property
    def scale(self) -> tuple[float, float]:
        return self.resized[1] / self.patch_size[1], self.resized[0] / self.patch_size[0]

    @property
    def is_identity(self) -> bool:
        return self.resized == self.patch_size == self.input_size

    def intrinsics(self, K_patch: torch.Tensor) -> torch.Tensor:
        """K of the network input for patch cameras (b, 3, 3)."""
        sx, sy = self.scale
        K = K_patch.clone()
        K[:, 0, 0] *= sx
        K[:, 1, 1] *= sy
        K[:, 0, 2] = sx * (K_patch[:, 0, 2] + 0.5) - 0.5 + self.pad[1]
        K[:, 1, 2] = sy * (K_patch[:, 1, 2] + 0.5) - 0.5 + self.pad[0]
        return K

    def images(self, patches: torch.Tensor) -> torch.Tensor:
        """Patches (b, 3, h, w) -> network input (b, 3, H_in, W_in), padding with the pad value."""
        x = patches
        if self.resized != self.patch_size:
            # plain bilinear, no antialiasing: what the families' own recipes do (cv2 INTER_LINEAR)
            x = F.interpolate(x, size=self.resized, mode="bilinear", align_corners=False)
        if self.input_size != self.resized:
            out = torch.empty((x.shape[0], 3, *self.input_size), dtype=x.dtype, device=x.device)
            for channel, value in enumerate(self.pad_value):
                out[:, channel].fill_(value)
            top, left = self.pad
            out[:, :, top : top + self.resized[0], left : left + self.resized[1]] = x
            x = out
        return x

    def fit_output(self, y: torch.Tensor) -> torch.Tensor:
        """A network output (b, h', w') at the input size (b, H_in, W_in): interpolated with ``output_resize``
        when the family's output has another size (same field of view), else unchanged."""
        if self.output_resize is not None and tuple(y.shape[-2:]) != self.input_size:
            y = F.interpolate(y.unsqueeze(1), size=self.input_size, mode=self.output_resize, align_corners=False)[:, 0]
        return y

    def to_patch(self, y: torch.Tensor, *, is_depth: bool) -> torch.Tensor:
        """A network output map (b, H_in, W_in) cut and resized back to the patch (b, h, w), values unchanged.

        Depth is resized bilinearly, other maps (confidence, masks) with ``nearest-exact``.
        """
        y = self.fit_output(y)
        top, left = self.pad
        y = y[:, top : top + self.resized[0], left : left + self.resized[1]]
        if self.resized != self.patch_size:
            mode = "bilinear" if is_depth else "nearest-exact"
            kw = {"align_corners": False} if mode == "bilinear" else {}
            y = F.interpolate(y.unsqueeze(1), size=self.patch_size, mode=mode, **kw)[:, 0]
        return y

    def network_depth(self, y: torch.Tensor) -> torch.Tensor:
        """The network's depth output (b, h', w') as depth at the input size: fitted, inverted if inverse
        (canonical-space for a canonical-focal model)."""
        y = self.fit_output(y)
        if self.inverse is not None:
            scale, shift = self.inverse
            y = 1.0 / torch.clamp(scale * y + shift, min=1e-8)
        return y

    def depth_scale(self, K_in: torch.Tensor) -> torch.Tensor:
        """(b,) factors from the network's depth to metric depth: f_in / canonical_focal, or 1."""
        if self.canonical_focal is None:
            return torch.ones(K_in.shape[0], dtype=torch.float32, device=K_in.device)
        return K_in[:, 0, 0].float() / self.canonical_focal

    def output(self, y: torch.Tensor, K_in: torch.Tensor, *, is_depth: bool) -> torch.Tensor:
        """Network output (b, h', w') -> patch map (b, h, w); depth also inverted, rescaled and clamped as
        the constraints say (each once)."""
        if not is_depth:
            return self.to_patch(y, is_depth=False)
        y = self.to_patch(self.network_depth(y), is_depth=True)
        if self.canonical_focal is not None:
            y = y * self.depth_scale(K_in).to(device=y.device, dtype=y.dtype).view(-1, 1, 1)
        if self.depth_clamp is not None:
            y = torch.clamp(y, *self.depth_clamp)
        return y


def plan_model_input(patch_size: tuple[int, int], constraints: InputConstraints, scale: float = 1.0) -> InputTransform:
    """The resize and padding that make an (h, w) patch acceptable to the model.

    A fixed ``input_size`` gets a keep-aspect resize and centred padding; otherwise the patch is
    resized by ``scale`` (the full-image path uses render_focal / f so that the network sees the
    focal it must see), then only to enter ``pixel_range``, and padded (never resized) for
    ``aspect_range`` and ``stride``.
    """
    c = constraints
    h, w = patch_size
    if c.input_size is not None:
        H_in, W_in = c.input_size
        s = min(H_in / h, W_in / w)
        hr, wr = min(H_in, max(1, round(h * s))), min(W_in, max(1, round(w * s)))
    else:
        hr, wr = (h, w) if scale == 1.0 else (max(1, round(h * scale)), max(1, round(w * scale)))
        if c.pixel_range is not None and not (c.pixel_range[0] <= hr * wr <= c.pixel_range[1]):
            target = min(max(hr * wr, c.pixel_range[0]), c.pixel_range[1])
            s = math.sqrt(target / (h * w))
            hr, wr = max(1, round(h * s)), max(1, round(w * s))
        H_in, W_in = hr, wr
        if c.aspect_range is not None:
            if W_in / H_in < c.aspect_range[0]:
                W_in = math.ceil(H_in * c.aspect_range[0])
            elif W_in / H_in > c.aspect_range[1]:
                H_in = math.ceil(W_in / c.aspect_range[1])
        H_in = math.ceil(H_in / c.stride) * c.stride
        W_in = math.ceil(W_in / c.stride) * c.stride
    pad = ((H_in - hr) // 2, (W_in - wr) // 2)
    inverse = (c.inverse_scale, c.inverse_shift) if c.output == "inverse" else None
    return InputTransform((h, w), (hr, wr), (H_in, W_in), pad, c.pad_value, c.canonical_focal,
                          output_resize=c.output_resize, inverse=inverse, depth_clamp=c.depth_clamp)
