"""Every figure patchwrap draws: the evaluation / demo figure (``figure_NNN_<frame>.png``) and the predict
colour map (``<image>_color.png``), drawn with OpenCV and numpy only.

Conventions shared by all panels (``LEGEND`` says them in the evaluation figure):

* depth: colour ~ 1 / depth (OpenCV's MAGMA: near = bright, far = dark), with a colour bar in metres; the
  ground truth and every method share one scale;
* error: AbsRel = |pred - gt| / gt (VIRIDIS: dark = small, yellow = ``ERROR_MAX`` or more), with its own bar;
* "no prediction" / "no ground truth": grey hatching (``HATCH_BACKGROUND`` / ``HATCH_STRIPE``), never black;
* patch layout: each patch outlined in its own colour (``patch_colors``) and numbered at its centre.

``eval_figure`` and ``render_predict`` return a ``Figure``: the image and, per panel, its title, kind and
where its image and colour bar lie (what the tests read); ``predict_figure`` is the image alone.
"""

from __future__ import annotations

import colorsys
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import cv2
import numpy as np

from patchwrap.io import colorize_depth, inverse_depth_range

from .metrics import scored_pixels

__all__ = ["Figure", "Panel", "PALETTE", "HATCH_BACKGROUND", "HATCH_STRIPE", "ERROR_MAX", "LEGEND",
           "patch_colors", "hatch", "depth_ticks", "eval_figure", "render_predict", "predict_figure",
           "figure_filename", "safe_name"]

#: grey hatching: where there is no prediction / no ground truth (distinct from far, which is dark)
HATCH_BACKGROUND = (208, 208, 208)
HATCH_STRIPE = (150, 150, 150)
#: qualitative palette (Tableau 10 without its grey, then Okabe-Ito); more patches get golden-ratio hues
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (188, 189, 34), (23, 190, 207), (240, 228, 66), (0, 114, 178), (204, 121, 167))
#: AbsRel at and above which the error map saturates
ERROR_MAX = 0.5
LEGEND = (
    "How to read this figure",
    "Rows: one per method; columns: patch layout | depth | error.",
    "Depth: colour ~ 1/depth, near = bright, far = dark; one",
    "  scale for ground truth and all methods (bar in metres).",
    f"Error: AbsRel = |pred - gt| / gt; dark = 0, yellow >= {ERROR_MAX:g}.",
    "Grey hatching = no prediction / no ground truth (NOT far).",
    "Layout: each patch outlined in its own colour, numbered.",
)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE, _BLACK = (255, 255, 255), (0, 0, 0)
_DEPTH_TICKS = (1, 10, 100, 2, 5, 20, 50, 3, 30, 200, 500, 0.5, 0.2, 0.1, 1000, 15, 7, 40, 60, 80, 4, 1.5, 0.3,
                2.5, 25, 6, 8, 12, 1.2)


@dataclass
class Panel:
    """One panel of a figure: ``box`` = (x, y, w, h) of its image in the figure, ``colorbar`` the same of its
    colour bar (None without one), ``colors`` the patch outline colours of a layout panel (RGB)."""

    title: str
    kind: str  # "image", "ground_truth", "layout", "depth", "error", "legend"
    box: tuple[int, int, int, int]
    colorbar: Optional[tuple[int, int, int, int]] = None
    colorbar_label: Optional[str] = None
    colors: tuple[tuple[int, int, int], ...] = ()
    method: Optional[str] = None


@dataclass
class Figure:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    title: str
    panels: list[Panel] = field(default_factory=list)

    def panel(self, kind: str, method: Optional[str] = None) -> Panel:
        return next(p for p in self.panels if p.kind == kind and p.method == method)

    def crop(self, panel: Panel) -> np.ndarray:
        x, y, w, h = panel.box
        return self.image[y:y + h, x:x + w]


def safe_name(name: str, limit: int = 80) -> str:
    """``name`` with every run of characters outside ``A-Za-z0-9._-`` replaced by ``_`` (no leading dot)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).lstrip("._")[:limit] or "frame"


def figure_filename(index: int, name: str) -> str:
    """``figure_000_<frame>.png``: the figure's index and its frame, filesystem-safe."""
    return f"figure_{index:03d}_{safe_name(name)}.png"


def patch_colors(n: int) -> list[tuple[int, int, int]]:
    """``n`` distinct outline colours (RGB): ``PALETTE``, then golden-ratio hues."""
    out = list(PALETTE[:n])
    k = 0
    while len(out) < n:
        r, g, b = colorsys.hsv_to_rgb((0.13 + 0.618034 * k) % 1.0, 0.85, 0.95)
        c = (int(r * 255), int(g * 255), int(b * 255))
        k += 1
        if c not in out and c not in (HATCH_BACKGROUND, HATCH_STRIPE):
            out.append(c)
    return out


def hatch(image: np.ndarray, mask: np.ndarray, *, spacing: Optional[int] = None) -> np.ndarray:
    """``image`` with grey diagonal hatching where ``mask``: no data, drawn unlike any depth or error colour."""
    out = image.copy()
    h, w = mask.shape
    spacing = spacing or max(6, min(h, w) // 40)
    yy, xx = np.mgrid[:h, :w]
    stripe = (xx + yy) % spacing < max(2, spacing // 3)
    out[mask] = HATCH_BACKGROUND
    out[mask & stripe] = HATCH_STRIPE
    return out


def _font(width: int) -> int:
    """Text height in pixels for a panel ``width`` wide: readable once the figure is shrunk to a page."""
    return max(11, round(width / 42))


def _scale(px: float) -> float:
    return px / 22.0


def _thick(px: float) -> int:
    return max(1, round(px / 14))


def _text_width(text: str, px: float) -> int:
    return cv2.getTextSize(text, _FONT, _scale(px), _thick(px))[0][0]


def _fit(text: str, px: float, width: int) -> tuple[str, float]:
    """Shrink the text (to 70 %) then cut it (``...``) until it fits ``width`` pixels."""
    size = px
    while _text_width(text, size) > width and size > 0.7 * px:
        size -= 0.5
    while _text_width(text, size) > width and len(text) > 4:
        text = text[:-4] + "..."
    return text, size


def _put(img: np.ndarray, text: str, org: tuple[int, int], px: float, color=_BLACK, width: Optional[int] = None) -> None:
    """Text with its baseline at ``org`` (fitted to ``width`` if given)."""
    if width is not None:
        text, px = _fit(text, px, width)
    cv2.putText(img, text, (int(org[0]), int(org[1])), _FONT, _scale(px), color, _thick(px), cv2.LINE_AA)


def _grow(mask_values: np.ndarray, valid: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Sparse data made visible: each valid pixel spread to a (2r+1)^2 square (the largest value wins)."""
    if radius <= 0:
        return mask_values, valid
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    values = np.where(valid, mask_values, 0).astype(np.float32)
    return cv2.dilate(values, kernel), cv2.dilate(valid.astype(np.uint8), kernel) > 0


def _depth_image(depth: np.ndarray, valid: np.ndarray, inv_range: tuple[float, float], grow: int = 0) -> np.ndarray:
    inv = np.where(valid, 1.0 / np.maximum(depth, 1e-6), 0.0)
    inv, valid = _grow(inv, valid, grow)
    shown = np.where(valid, 1.0 / np.maximum(inv, 1e-12), 0.0).astype(np.float32)
    return hatch(colorize_depth(shown, valid, inv_range=inv_range), ~valid)


def _error_image(err: np.ndarray, valid: np.ndarray, grow: int = 0) -> np.ndarray:
    err, valid = _grow(err, valid, grow)
    norm = (np.clip(err / ERROR_MAX, 0, 1) * 255).astype(np.uint8)
    colored = cv2.cvtColor(cv2.applyColorMap(norm, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    return hatch(colored, ~valid)


def _layout_image(rgb: np.ndarray, layout: Any, px: float, dim: float = 0.8) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """The image (times ``dim``) with each patch outlined in its own colour and numbered at its centre."""
    out = np.ascontiguousarray((rgb.astype(np.float32) * dim).astype(np.uint8))
    patches = list(getattr(layout, "patches", layout or ()))
    colors = patch_colors(len(patches))
    h, w = rgb.shape[:2]
    thickness = max(2, round(min(h, w) / 150))
    shift = 4
    corners = [np.asarray(p.footprint() if hasattr(p, "footprint") else p, np.float64) for p in patches]
    for c, color in zip(corners, colors):
        pts = np.round(c * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, color, thickness, cv2.LINE_AA, shift)
    for i, (c, color) in enumerate(zip(corners, colors)):
        label = str(i + 1)
        (tw, th), base = cv2.getTextSize(label, _FONT, _scale(px), _thick(px))
        cx = int(np.clip(c[:, 0].mean(), tw / 2 + 2, w - tw / 2 - 2))
        cy = int(np.clip(c[:, 1].mean(), th / 2 + 2, h - th / 2 - base - 2))
        x0, y0 = cx - tw // 2 - 3, cy - th // 2 - 3
        cv2.rectangle(out, (x0, y0), (x0 + tw + 6, y0 + th + base + 6), _BLACK, -1)
        cv2.putText(out, label, (x0 + 3, y0 + th + 3), _FONT, _scale(px), color, _thick(px), cv2.LINE_AA)
    return out, colors


def depth_ticks(inv_range: tuple[float, float], width: int, px: float) -> list[tuple[float, int]]:
    """(depth in m, x) colour bar ticks of ``width`` pixels on the inverse-depth scale ``inv_range``: round
    depths, their labels never overlapping."""
    lo, hi = float(inv_range[0]), float(inv_range[1])
    span = max(hi - lo, 1e-12)
    placed: list[tuple[float, int, int]] = []
    for d in _DEPTH_TICKS:
        x = (1.0 / d - lo) / span * (width - 1)
        if not 0 <= x <= width - 1:
            continue
        half = _text_width(_fmt(d), px) // 2 + max(4, int(px))
        if all(abs(x - px_) > half + h_ for _, px_, h_ in placed):
            placed.append((d, int(round(x)), half))
    return sorted(((d, x) for d, x, _ in placed), key=lambda t: t[1])


def _fmt(v: float) -> str:
    return f"{v:g}"


def _bar(width: int, px: float, kind: str,
         inv_range: Optional[tuple[float, float]] = None) -> tuple[np.ndarray, str, tuple[int, int, int, int]]:
    """A horizontal colour bar block ``width`` wide: bar, ticks with labels, the bar's label; returns the block,
    the label and the bar's (x, y, w, h) in it."""
    bw, bh = int(width * 0.8), max(8, int(px))
    x0, y0 = (width - bw) // 2, int(px * 0.4)
    block = np.full((int(y0 + bh + px * 3.3), width, 3), 255, np.uint8)
    ramp = np.linspace(0, 255, bw).astype(np.uint8)[None].repeat(bh, 0)
    if kind == "depth":
        cmap = cv2.COLORMAP_MAGMA
        ticks = [(_fmt(d), x) for d, x in depth_ticks(inv_range, bw, px)]
        label = "depth [m]  (colour ~ 1/depth: far = dark, near = bright)"
    else:
        cmap = cv2.COLORMAP_VIRIDIS
        ticks = [(f"{v:g}" if v < ERROR_MAX else f">={v:g}", int(round(v / ERROR_MAX * (bw - 1))))
                 for v in np.linspace(0, ERROR_MAX, 6)]
        label = "AbsRel = |pred - gt| / gt"
    block[y0:y0 + bh, x0:x0 + bw] = cv2.cvtColor(cv2.applyColorMap(ramp, cmap), cv2.COLOR_BGR2RGB)
    cv2.rectangle(block, (x0 - 1, y0 - 1), (x0 + bw, y0 + bh), _BLACK, 1)
    tick_px = px * 0.85
    for text, x in ticks:
        cv2.line(block, (x0 + x, y0 + bh), (x0 + x, y0 + bh + int(px * 0.3)), _BLACK, max(1, _thick(px) - 1))
        tw = _text_width(text, tick_px)
        tx = int(np.clip(x0 + x - tw / 2, 0, width - tw))
        _put(block, text, (tx, y0 + bh + int(px * 1.35)), tick_px)
    text, size = _fit(label, px * 0.9, width - 4)
    _put(block, text, ((width - _text_width(text, size)) // 2, y0 + bh + int(px * 2.7)), size)
    return block, label, (x0, y0, bw, bh)


def _cell(img: np.ndarray, title: str, px: float, below: Optional[np.ndarray], below_height: int) -> np.ndarray:
    """Title strip, the panel image, then ``below`` (a colour bar or legend, padded to ``below_height``)."""
    h, w = img.shape[:2]
    strip = int(px * 1.8)
    cell = np.full((strip + h + below_height, w, 3), 255, np.uint8)
    text, size = _fit(title, px, w - 8)
    _put(cell, text, (4, int(strip * 0.72)), size)
    cell[strip:strip + h] = img
    if below is not None:
        cell[strip + h:strip + h + below.shape[0]] = below[:below_height]
    return cell


def _legend(width: int, height: int, px: float, lines: Sequence[str]) -> np.ndarray:
    block = np.full((height, width, 3), 255, np.uint8)
    longest = max(lines, key=lambda s: _text_width(s, px))
    size = px
    while _text_width(longest, size) > width - 16 and size > 6:
        size -= 0.5
    step = min(size * 1.55, (height - 8) / max(len(lines), 1))
    size = min(size, step / 1.3)
    for i, line in enumerate(lines):
        _put(block, line, (8, int(8 + size + i * step)), size, _BLACK if i else (40, 40, 160))
    return block


def _grid(cells: list[list[np.ndarray]], gap: int) -> tuple[np.ndarray, list[list[tuple[int, int]]]]:
    """Cells (all of one size) in rows with ``gap`` white pixels between; returns the image and each cell's origin."""
    ch, cw = cells[0][0].shape[:2]
    cols = max(len(r) for r in cells)
    out = np.full((len(cells) * (ch + gap) + gap, cols * (cw + gap) + gap, 3), 255, np.uint8)
    origins = []
    for r, row in enumerate(cells):
        origins.append([])
        for c, cell in enumerate(row):
            y, x = gap + r * (ch + gap), gap + c * (cw + gap)
            out[y:y + ch, x:x + cw] = cell
            origins[-1].append((x, y))
    return out, origins


def _layout_title(method: str, layout: Any) -> str:
    n = len(layout.patches)
    h, w = layout.patch_size
    if layout.method == "full":
        return f"{method} layout: the whole image, 1 pass at {h}x{w}"
    return f"{method} layout: {n} patch{'es' if n != 1 else ''} of {h}x{w}, f'={layout.focal:.0f} px, " \
           f"{100 * layout.coverage:.0f}% covered"


def eval_figure(rgb: np.ndarray, gt: np.ndarray, preds: Mapping[str, Any], *, name: str = "",
                min_depth: float = 1e-3, max_depth: float = 80.0, crop: Optional[str] = None) -> Figure:
    """The evaluation figure: a header row (image, ground truth, legend), then per method (``preds``: name ->
    an object with ``depth``, ``valid`` and ``layout``, e.g. a ``Prediction``) its patch layout, its depth on the
    ground truth's colour scale and its AbsRel error map, each with a title and colour bar. The error map and
    the AbsRel in its title cover the pixels the report scores for the method alone ("own" pixels: ground truth
    in [min_depth, max_depth], inside ``crop``, predicted), the prediction clipped to the range as there."""
    h, w = gt.shape
    px = _font(w)
    gt = np.asarray(gt, np.float32)
    valid_gt = gt > 0
    inv_range = inverse_depth_range(gt, valid_gt) or (1 / max_depth, 1.0)
    sparse = valid_gt.mean() < 0.3
    grow = max(1, round(min(h, w) / 180)) if sparse else 0
    enlarged = ", points enlarged" if sparse else ""
    depth_bar, depth_label, depth_box = _bar(w, px, "depth", inv_range)
    err_bar, err_label, err_box = _bar(w, px, "error")
    below = max(depth_bar.shape[0], err_bar.shape[0])
    strip = int(px * 1.8)
    rows: list[list[np.ndarray]] = []
    meta: list[list[tuple[str, str, Optional[str], Optional[tuple], tuple, Optional[str]]]] = []

    gt_title = f"ground truth ({100 * valid_gt.mean():.0f}% of pixels{enlarged}; hatched = no ground truth)"
    legend = _legend(w, h + strip + below, px * 0.95, LEGEND)
    rows.append([_cell(rgb, f"image {name} ({h}x{w} px)", px, None, below),
                 _cell(_depth_image(gt, valid_gt, inv_range, grow), gt_title, px, depth_bar, below),
                 legend])
    meta.append([(f"image {name}", "image", None, None, (), None),
                 (gt_title, "ground_truth", None, depth_box, (), depth_label),
                 ("How to read this figure", "legend", None, None, (), None)])
    for method, p in preds.items():
        depth, valid = np.asarray(p.depth, np.float32), np.asarray(p.valid, bool)
        lay, colors = _layout_image(rgb, p.layout, px)
        lay_title = _layout_title(method, p.layout)
        missing = 100 * (1 - valid.mean())
        d_title = f"{method} depth" + (f" ({missing:.0f}% hatched = no prediction)" if missing > 0 else "")
        both = scored_pixels(depth, gt, valid, min_depth=min_depth, max_depth=max_depth, crop=crop)
        err = np.zeros_like(gt)
        clipped = np.clip(depth[both], min_depth, max_depth)
        err[both] = np.abs(clipped - gt[both]) / gt[both]
        mean = float(err[both].mean()) if both.any() else float("nan")
        e_title = f"{method} error: AbsRel {mean:.3f} (hatched = not scored: no gt / no prediction)"
        rows.append([_cell(lay, lay_title, px, _legend(w, below, px * 0.9, [
                        f"{len(colors)} patch{'es' if len(colors) != 1 else ''}: each outline colour and number "
                        "is one patch"]), below),
                     _cell(_depth_image(depth, valid, inv_range), d_title, px, depth_bar, below),
                     _cell(_error_image(err, both, grow), e_title, px, err_bar, below)])
        meta.append([(lay_title, "layout", method, None, tuple(colors), None),
                     (d_title, "depth", method, depth_box, (), depth_label),
                     (e_title, "error", method, err_box, (), err_label)])
    gap = max(4, px // 2)
    grid, origins = _grid(rows, gap)
    title = f"frame {name}: " + " / ".join(preds) + " vs ground truth"
    head = int(px * 2.4)
    image = np.full((grid.shape[0] + head, grid.shape[1], 3), 255, np.uint8)
    _put(image, title, (gap + 4, int(head * 0.75)), px * 1.3, width=grid.shape[1] - 2 * gap)
    image[head:] = grid
    panels = []
    for row_meta, row_origin in zip(meta, origins):
        for (t, kind, method, bar_box, colors, bar_label), (x, y) in zip(row_meta, row_origin):
            y += head
            box = (x, y + strip, w, h) if kind != "legend" else (x, y, w, h + strip + below)
            bar = None if bar_box is None else (x + bar_box[0], y + strip + h + bar_box[1], bar_box[2], bar_box[3])
            panels.append(Panel(t, kind, box, bar, bar_label, colors, method))
    return Figure(image, title, panels)


def render_predict(rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout: Any = None, *,
                   title: Optional[str] = None) -> Figure:
    """The predict colour map as a ``Figure`` (one panel, kind "depth"): depth coloured on its own 2-98 %
    inverse-depth range, hatched where there is no prediction, each patch outlined in its own colour and
    numbered, a title and a colour bar in metres."""
    depth = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool)
    h, w = depth.shape
    px = _font(w)
    inv_range = inverse_depth_range(depth, valid) or (1 / 80.0, 1.0)
    img = _depth_image(depth, valid, inv_range)
    colors: list[tuple[int, int, int]] = []
    if layout is not None:
        img, colors = _layout_image(img, layout, px, dim=1.0)
    if title is None:
        title = "predicted depth"
        if layout is not None:
            n = len(layout.patches)
            title += f" ({layout.method}, {n} patch{'es' if n != 1 else ''} outlined and numbered)"
    missing = 100 * (1 - valid.mean())
    if missing > 0:
        title += f"; {missing:.0f}% hatched = no prediction"
    bar, label, bar_box = _bar(w, px, "depth", inv_range)
    cell = _cell(img, title, px, bar, bar.shape[0])
    strip = int(px * 1.8)
    panel = Panel(title, "depth", (0, strip, w, h), (bar_box[0], strip + h + bar_box[1], bar_box[2], bar_box[3]),
                  label, tuple(colors))
    return Figure(cell, title, [panel])


def predict_figure(rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout: Any = None, *,
                   title: Optional[str] = None) -> np.ndarray:
    """``<image>_color.png`` of ``patchwrap predict``: (H', W', 3) uint8 RGB (see ``render_predict``; ``rgb``, the
    input image, is not drawn: the map is the depth alone, so its colours read against the bar)."""
    return render_predict(rgb, depth, valid, layout, title=title).image
