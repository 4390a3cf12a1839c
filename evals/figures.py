"""Every figure patchwrap draws: the evaluation / demo figure (``figure_NNN_<frame>.png``) and the predict
colour map (``<image>_color.png``), drawn with OpenCV and numpy only.

Conventions shared by all panels (``LEGEND`` says them in the evaluation figure):

* depth: colour ~ 1 / depth (OpenCV's MAGMA: near = bright, far = dark), with a colour bar in metres; the
  ground truth and every method share one scale;
* error: AbsRel = |pred - gt| / gt (VIRIDIS: dark = small, yellow = ``ERROR_MAX`` or more), with its own bar;
* "no prediction" / "no ground truth" / "outside the camera's view" (beyond a fisheye's image circle, on a
  masked ego car): grey hatching (``HATCH_BACKGROUND`` / ``HATCH_STRIPE``), never black;
* patch layout: each patch outlined in its own colour (``patch_colors``) and numbered at its centre; patches of
  a non-pinhole camera are curved outlines (``PatchLayout.footprint_outline``), split where they cross a
  panorama's seam.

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

from patchwrap.data.io import colorize_depth, inverse_depth_range

from .metrics import scored_pixels

__all__ = ["Figure", "Panel", "PALETTE", "HATCH_BACKGROUND", "HATCH_STRIPE", "ERROR_MAX", "LEGEND", "LEGEND_ANY_CAMERA",
           "patch_outlines",
           "patch_colors", "hatch", "depth_ticks", "eval_figure", "render_predict", "predict_figure",
           "figure_filename", "safe_name", "align_figure", "seam_mask", "RATIO_MAX"]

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
#: the legend's lines for a non-pinhole camera (depth may be distance along the ray; the view has a border)
LEGEND_ANY_CAMERA = (
    "How to read this figure",
    "Rows: one per method; columns: patch layout | depth | error.",
    "Depth: colour ~ 1/depth, near = bright, far = dark; one",
    "  scale for ground truth and all methods (bar in metres).",
    f"Error: AbsRel = |pred - gt| / gt; dark = 0, yellow >= {ERROR_MAX:g}.",
    "Grey hatching = no prediction / no ground truth, or",
    "  outside the camera's view (NOT far).",
    "Layout: each patch's border in the image (curved: the",
    "  lens bends straight lines), own colour, numbered.",
)
#: |log-ratio| at and above which the alignment panel saturates (about a 15% change)
RATIO_MAX = 0.15
#: panels of images narrower than this are enlarged by an integer factor (nearest), so titles and bars stay legible
MIN_PANEL_WIDTH = 320
#: what the depth of each kind is called in titles and on the colour bar
QUANTITY = {"z": "depth", "distance": "distance"}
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
    #: each image pixel is drawn as scale x scale figure pixels (small images are enlarged to stay legible)
    scale: int = 1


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

    def pixels(self, panel: Panel) -> np.ndarray:
        """The panel at the image's own resolution: one figure pixel per image pixel (the centre of each
        ``scale`` x ``scale`` block of an enlarged panel)."""
        s = panel.scale
        return self.crop(panel)[s // 2::s, s // 2::s]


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


def _enlarge_factor(width: int) -> int:
    """The integer factor a panel of an image ``width`` wide is drawn at (1 from ``MIN_PANEL_WIDTH`` on)."""
    return max(1, -(-MIN_PANEL_WIDTH // max(int(width), 1)))


def _up(a: np.ndarray, s: int) -> np.ndarray:
    """An (H, W, ...) array enlarged s times by repetition (nearest)."""
    return a if s == 1 else np.repeat(np.repeat(a, s, axis=0), s, axis=1)


def _depth_image(depth: np.ndarray, valid: np.ndarray, inv_range: tuple[float, float], grow: int = 0,
                 scale: int = 1) -> np.ndarray:
    inv = np.where(valid, 1.0 / np.maximum(depth, 1e-6), 0.0)
    inv, valid = _grow(inv, valid, grow)
    shown = np.where(valid, 1.0 / np.maximum(inv, 1e-12), 0.0).astype(np.float32)
    return hatch(_up(colorize_depth(shown, valid, inv_range=inv_range), scale), ~_up(valid, scale))


def _error_image(err: np.ndarray, valid: np.ndarray, grow: int = 0, scale: int = 1) -> np.ndarray:
    err, valid = _grow(err, valid, grow)
    norm = (np.clip(err / ERROR_MAX, 0, 1) * 255).astype(np.uint8)
    colored = cv2.cvtColor(cv2.applyColorMap(norm, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    return hatch(_up(colored, scale), ~_up(valid, scale))


def _split_at_jumps(pts: np.ndarray, image_size: tuple[int, int]) -> list[np.ndarray]:
    """A closed border polyline (P, 2) as the runs to draw: one closed run, or open runs cut where consecutive
    points jump (a panorama's seam, a stretch the camera cannot see)."""
    if len(pts) <= 8:  # a quadrilateral: straight sides of any length
        return [pts]
    step = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)  # step[i]: from point i to point i + 1
    limit = max(10.0 * float(np.median(step)), 0.25 * min(image_size))
    cuts = np.flatnonzero(step > limit)
    if not len(cuts):
        return [pts]
    start = (cuts[-1] + 1) % len(pts)  # begin just after a cut: every run ends at one
    ring = np.roll(pts, -start, axis=0)
    ends = np.sort((cuts - start) % len(pts))
    runs, a = [], 0
    for e in ends:
        if e + 1 - a >= 2:
            runs.append(ring[a:e + 1])
        a = e + 1
    return runs


def patch_outlines(layout: Any, samples: int = 32) -> list[tuple[list[np.ndarray], tuple[float, float]]]:
    """Per patch of ``layout`` (a PatchLayout, or a list of (4, 2) quadrilaterals): the polylines of its border
    in the image (``PatchLayout.footprint_outline``: straight for pinhole sources, curved through any other
    camera, cut at a panorama's seam) and the image point of its centre (where its number goes)."""
    patches = list(getattr(layout, "patches", layout or ()))
    size = tuple(getattr(layout, "image_size", (0, 0)))
    out = []
    for i, p in enumerate(patches):
        if hasattr(layout, "footprint_outline"):
            pts = np.asarray(layout.footprint_outline(i, samples) if getattr(p, "H", None) is None
                             else layout.footprint_outline(i), np.float64).reshape(-1, 2)
        else:
            pts = np.asarray(p.footprint() if hasattr(p, "footprint") else p, np.float64).reshape(-1, 2)
        centre = (float(pts[:, 0].mean()), float(pts[:, 1].mean())) if len(pts) else (float("nan"),) * 2
        if getattr(p, "H", 0) is None:  # a ray patch: its centre is where its optical axis lands
            xy, ok = layout.source_camera.project(np.asarray(p.direction, np.float64)[None])
            if bool(ok[0]):
                centre = (float(xy[0, 0]), float(xy[0, 1]))
        out.append((_split_at_jumps(pts, size if all(size) else (1 << 30, 1 << 30)) if len(pts) else [], centre))
    return out


def _layout_image(rgb: np.ndarray, layout: Any, px: float, dim: float = 0.8, outside: Optional[np.ndarray] = None,
                  scale: int = 1) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """The image (times ``dim``) with each patch outlined in its own colour and numbered at its centre;
    ``outside`` (H, W) bool: pixels outside the camera's view, hatched. ``scale``: ``rgb`` is the image enlarged
    that many times (the outlines are drawn at that resolution: pixel x is drawn at s (x + 0.5) - 0.5)."""
    out = np.ascontiguousarray((rgb.astype(np.float32) * dim).astype(np.uint8))
    if outside is not None and outside.any():
        out = hatch(out, _up(outside, scale))
    outlines = [([scale * (r + 0.5) - 0.5 for r in runs], (scale * (c[0] + 0.5) - 0.5, scale * (c[1] + 0.5) - 0.5))
                for runs, c in patch_outlines(layout)]
    colors = patch_colors(len(outlines))
    h, w = rgb.shape[:2]
    thickness = max(2, round(min(h, w) / 150))
    shift = 4
    for (runs, _), color in zip(outlines, colors):
        for run in runs:
            pts = np.round(run * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
            closed = len(runs) == 1
            cv2.polylines(out, [pts], closed, color, thickness, cv2.LINE_AA, shift)
    for i, ((_, (mx, my)), color) in enumerate(zip(outlines, colors)):
        if not (np.isfinite(mx) and np.isfinite(my)):
            continue
        label = str(i + 1)
        (tw, th), base = cv2.getTextSize(label, _FONT, _scale(px), _thick(px))
        cx = int(np.clip(mx, tw / 2 + 2, w - tw / 2 - 2))
        cy = int(np.clip(my, th / 2 + 2, h - th / 2 - base - 2))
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


def _bar(width: int, px: float, kind: str, inv_range: Optional[tuple[float, float]] = None,
         quantity: str = "depth") -> tuple[np.ndarray, str, tuple[int, int, int, int]]:
    """A horizontal colour bar block ``width`` wide: bar, ticks with labels, the bar's label; returns the block,
    the label and the bar's (x, y, w, h) in it."""
    bw, bh = int(width * 0.8), max(8, int(px))
    x0, y0 = (width - bw) // 2, int(px * 0.4)
    block = np.full((int(y0 + bh + px * 3.3), width, 3), 255, np.uint8)
    ramp = np.linspace(0, 255, bw).astype(np.uint8)[None].repeat(bh, 0)
    if kind == "depth":
        cmap = cv2.COLORMAP_MAGMA
        ticks = [(_fmt(d), x) for d, x in depth_ticks(inv_range, bw, px)]
        label = ("depth [m]  (colour ~ 1/depth: far = dark, near = bright)" if quantity == "depth" else
                 f"{quantity} along the ray [m] (far = dark)")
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


def _strip(px: float, lines: int = 1) -> int:
    """Height of a title strip of ``lines`` lines."""
    return int(px * 1.8) + int(px * 1.3) * (lines - 1)


def _title_lines(title: str, px: float, width: int, shrink: float = 0.8) -> list[str]:
    """The title as one line when it fits at ``shrink`` times its size, else two, split at the separator (" (",
    "; ", ", ", ": ") that balances them best (each then fitted by ``_fit``)."""
    if _text_width(title, shrink * px) <= width:
        return [title]
    best: Optional[tuple[float, list[str]]] = None
    for sep in (" (", "; ", ", ", ": ", " "):
        start = 0
        while (i := title.find(sep, start)) > 0:
            keep = sep.strip() if sep.strip() in (";", ",", ":") else ""
            a, b = title[:i] + keep, title[i + len(sep) - (1 if sep == " (" else 0):].strip()
            cost = max(_text_width(a, px), _text_width(b, px))
            if best is None or cost < best[0]:
                best = (cost, [a, b])
            start = i + 1
        if best is not None and best[0] <= width:
            break
    return best[1] if best is not None else [title]


def _cell(img: np.ndarray, title: str, px: float, below: Optional[np.ndarray], below_height: int,
          lines: int = 1) -> np.ndarray:
    """Title strip (``lines`` lines), the panel image, then ``below`` (a colour bar or legend, padded to
    ``below_height``)."""
    h, w = img.shape[:2]
    strip = _strip(px, lines)
    cell = np.full((strip + h + below_height, w, 3), 255, np.uint8)
    parts = _title_lines(title, px, w - 8, shrink=1.0) if lines > 1 else [title]
    for k, part in enumerate(parts[:lines]):
        text, size = _fit(part, px, w - 8)
        _put(cell, text, (4, int(px * 1.8 * 0.72) + k * int(px * 1.3)), size)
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
    camera = getattr(layout, "camera", None)
    if layout.method == "full":
        if camera is not None and not camera.is_pinhole:
            return f"{method} layout: the whole image as a pinhole of f={layout.focal:.0f} px, 1 pass at {h}x{w}"
        return f"{method} layout: the whole image, 1 pass at {h}x{w}"
    head = f"{method} layout: {n} patch{'es' if n != 1 else ''} of {h}x{w}, f'={layout.focal:.0f} px, "
    if camera is not None and not camera.is_pinhole:
        return head + f"covering {100 * layout.coverage:.0f}% of the view"
    return head + f"{100 * layout.coverage:.0f}% covered"


def _outside(camera: Any, shape: tuple[int, int]) -> Optional[np.ndarray]:
    """(H, W) bool: pixels a non-pinhole or masked camera does not see (None: it sees every pixel)."""
    if camera is None or (camera.is_pinhole and camera.mask is None):
        return None
    if tuple(camera.image_size) != tuple(shape):
        raise ValueError(f"camera (H, W) = {tuple(camera.image_size)} must match the image {tuple(shape)}")
    outside = ~camera.valid_mask()
    return outside if outside.any() else None


def eval_figure(rgb: np.ndarray, gt: np.ndarray, preds: Mapping[str, Any], *, name: str = "",
                min_depth: float = 1e-3, max_depth: float = 80.0, crop: Optional[str] = None,
                camera: Any = None, depth_kind: str = "z") -> Figure:
    """The evaluation figure: a header row (image, ground truth, legend), then per method (``preds``: name ->
    an object with ``depth``, ``valid`` and ``layout``, e.g. a ``Prediction``) its patch layout, its depth on the
    ground truth's colour scale and its AbsRel error map, each with a title and colour bar. The error map and
    the AbsRel in its title cover the pixels the report scores for the method alone ("own" pixels: ground truth
    in [min_depth, max_depth], inside ``crop``, predicted), the prediction clipped to the range as there.

    ``camera`` (a ``patchwrap.cameras`` camera, optional): pixels it does not see (outside a fisheye's image
    circle, a masked ego car) are hatched in the image and layout panels too; ``depth_kind`` ("z" or
    "distance") is what ``gt`` and the predictions hold, named in the titles and on the colour bar."""
    h0, w0 = gt.shape
    s = _enlarge_factor(w0)
    h, w = h0 * s, w0 * s  # the panels' size in the figure
    px = _font(w)
    gt = np.asarray(gt, np.float32)
    valid_gt = gt > 0
    outside = _outside(camera, (h0, w0))
    quantity = QUANTITY.get(depth_kind, "depth")
    wide = camera is not None and not camera.is_pinhole
    inv_range = inverse_depth_range(gt, valid_gt) or (1 / max_depth, 1.0)
    sparse = valid_gt.mean() < 0.3
    grow = max(1, round(min(h0, w0) / 180)) if sparse else 0
    enlarged = ", points enlarged" if sparse else ""
    depth_bar, depth_label, depth_box = _bar(w, px, "depth", inv_range, quantity)
    err_bar, err_label, err_box = _bar(w, px, "error")
    below = max(depth_bar.shape[0], err_bar.shape[0])
    seen = np.ones((h0, w0), bool) if outside is None else ~outside
    of = "of pixels" if outside is None else "of the view"

    what = "ground truth" if quantity == "depth" else f"ground truth {quantity}"
    gt_share = 100 * (valid_gt & seen).sum() / max(int(seen.sum()), 1)
    gt_title = f"{what} ({gt_share:.0f}% {of}{enlarged}; hatched = no ground truth)"
    shown = _up(rgb, s) if outside is None else hatch(_up(rgb, s), _up(outside, s))
    view = "" if camera is None or camera.is_pinhole else f", {camera.model}"
    hatched = "; hatched = outside the view" if outside is not None else ""
    image_title = f"image {name} ({h0}x{w0} px{view}{hatched})"
    specs: list[list[tuple[np.ndarray, str, Optional[np.ndarray]]]] = [[(shown, image_title, None), (
        _depth_image(gt, valid_gt, inv_range, grow, s), gt_title, depth_bar)]]
    meta: list[list[tuple[str, str, Optional[str], Optional[tuple], tuple, Optional[str]]]] = [
        [(image_title, "image", None, None, (), None), (gt_title, "ground_truth", None, depth_box, (), depth_label),
         ("How to read this figure", "legend", None, None, (), None)]]
    for method, p in preds.items():
        depth, valid = np.asarray(p.depth, np.float32), np.asarray(p.valid, bool)
        lay, colors = _layout_image(_up(rgb, s), p.layout, px, outside=outside, scale=s)
        lay_title = _layout_title(method, p.layout)
        missing = 100 * (seen & ~valid).sum() / max(int(seen.sum()), 1)
        shown_missing = f"{missing:.0f}%" if missing >= 1 or outside is None else f"{missing:.1f}%"
        d_title = f"{method} {quantity}" + ((f" ({shown_missing} hatched = no prediction)" if outside is None else
                                             f" ({shown_missing} of the view without prediction; hatched)")
                                            if missing > 0 else "")
        both = scored_pixels(depth, gt, valid, min_depth=min_depth, max_depth=max_depth, crop=crop)
        err = np.zeros_like(gt)
        clipped = np.clip(depth[both], min_depth, max_depth)
        err[both] = np.abs(clipped - gt[both]) / gt[both]
        mean = float(err[both].mean()) if both.any() else float("nan")
        e_title = f"{method} error: AbsRel {mean:.3f} (hatched = not scored: no gt / no prediction)"
        note = _legend(w, below, px * 0.9, [f"{len(colors)} patch{'es' if len(colors) != 1 else ''}: each outline "
                                            "colour and number is one patch"])
        specs.append([(lay, lay_title, note), (_depth_image(depth, valid, inv_range, scale=s), d_title, depth_bar),
                      (_error_image(err, both, grow, s), e_title, err_bar)])
        meta.append([(lay_title, "layout", method, None, tuple(colors), None),
                     (d_title, "depth", method, depth_box, (), depth_label),
                     (e_title, "error", method, err_box, (), err_label)])
    lines = max(len(_title_lines(t, px, w - 8)) for row in specs for _, t, _ in row)
    strip = _strip(px, lines)
    legend = _legend(w, h + strip + below, px * 0.95, LEGEND_ANY_CAMERA if wide or outside is not None else LEGEND)
    rows = [[_cell(img, t, px, under, below, lines) for img, t, under in row] for row in specs]
    rows[0].append(legend)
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
            panels.append(Panel(t, kind, box, bar, bar_label, colors, method, 1 if kind == "legend" else s))
    return Figure(image, title, panels)


def render_predict(rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout: Any = None, *,
                   title: Optional[str] = None, depth_kind: str = "z") -> Figure:
    """The predict colour map as a ``Figure`` (one panel, kind "depth"): depth coloured on its own 2-98 %
    inverse-depth range, hatched where there is no prediction (which includes whatever a non-pinhole camera
    does not see), each patch outlined in its own colour (curved through a non-pinhole camera) and
    numbered, a title and a colour bar in metres; ``depth_kind`` "distance" names the quantity so."""
    depth = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool)
    h, w = depth.shape
    px = _font(w)
    inv_range = inverse_depth_range(depth, valid) or (1 / 80.0, 1.0)
    img = _depth_image(depth, valid, inv_range)
    quantity = QUANTITY.get(depth_kind, "depth")
    colors: list[tuple[int, int, int]] = []
    if layout is not None:
        img, colors = _layout_image(img, layout, px, dim=1.0)
    outside = None if layout is None else _outside(getattr(layout, "camera", None), (h, w))
    if title is None:
        title = f"predicted {quantity}"
        if layout is not None:
            n = len(layout.patches)
            title += f" ({layout.method}, {n} patch{'es' if n != 1 else ''} outlined" + \
                     (" and numbered)" if outside is None else ")")
    # the strip's height follows the longest default title a panel of this width could have: figures of one image
    # size match whatever their layout and validity
    longest = "predicted distance (undistort, 10 patches outlined and numbered); 100% hatched = no prediction"
    lines = len(_title_lines(max(longest, title + "; 100% hatched = no prediction", key=len), px, w - 8))
    if outside is None:
        missing = 100 * (1 - valid.mean())
        if missing > 0:
            title += f"; {missing:.0f}% hatched = no prediction"
    else:  # a fisheye's corners are no missing prediction: count the share of the pixels the camera sees
        missing = 100 * (valid.size - outside.sum() - (valid & ~outside).sum()) / max(int((~outside).sum()), 1)
        title += f"; hatched = unseen or not predicted ({missing:.1f}% of the view)"
    bar, label, bar_box = _bar(w, px, "depth", inv_range, quantity)
    cell = _cell(img, title, px, bar, bar.shape[0], lines)
    strip = _strip(px, lines)
    panel = Panel(title, "depth", (0, strip, w, h), (bar_box[0], strip + h + bar_box[1], bar_box[2], bar_box[3]),
                  label, tuple(colors))
    return Figure(cell, title, [panel])


def predict_figure(rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout: Any = None, *,
                   title: Optional[str] = None, depth_kind: str = "z") -> np.ndarray:
    """``<image>_color.png`` of ``patchwrap predict``: (H', W', 3) uint8 RGB (see ``render_predict``; ``rgb``, the
    input image, is not drawn: the map is the depth alone, so its colours read against the bar)."""
    return render_predict(rgb, depth, valid, layout, title=title, depth_kind=depth_kind).image


def seam_mask(dominant: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels where the dominant patch (``patchwrap.merging.geometry.dominant_patch``) differs from the
    pixel to the right or below, both seen by some patch: the seams of a merge."""
    d = np.asarray(dominant)
    out = np.zeros(d.shape, bool)
    right = (d[:, 1:] != d[:, :-1]) & (d[:, 1:] >= 0) & (d[:, :-1] >= 0)
    down = (d[1:] != d[:-1]) & (d[1:] >= 0) & (d[:-1] >= 0)
    out[:, :-1] |= right
    out[:-1] |= down
    return out


def _diverging(values: np.ndarray, limit: float) -> np.ndarray:
    """(H, W) -> RGB uint8: blue (-limit or less) through white (0) to red (+limit or more)."""
    t = np.clip(values / limit, -1.0, 1.0)[..., None]
    white, blue, red = np.array([255.0, 255, 255]), np.array([33.0, 102, 172]), np.array([178.0, 24, 43])
    rgb = np.where(t < 0, white + (blue - white) * -t, white + (red - white) * t)
    return rgb.astype(np.uint8)


def _ratio_bar(width: int, px: float, limit: float) -> tuple[np.ndarray, str, tuple[int, int, int, int]]:
    """The log-ratio panel's colour bar, ticked as percent changes of depth."""
    bw, bh = int(width * 0.8), max(8, int(px))
    x0, y0 = (width - bw) // 2, int(px * 0.4)
    block = np.full((int(y0 + bh + px * 3.3), width, 3), 255, np.uint8)
    ramp = np.linspace(-limit, limit, bw)[None].repeat(bh, 0)
    block[y0:y0 + bh, x0:x0 + bw] = _diverging(ramp, limit)
    cv2.rectangle(block, (x0 - 1, y0 - 1), (x0 + bw, y0 + bh), _BLACK, 1)
    for v in np.linspace(-limit, limit, 5):
        x = int(round((v + limit) / (2 * limit) * (bw - 1)))
        text = f"{100 * (np.exp(v) - 1):+.0f}%"
        cv2.line(block, (x0 + x, y0 + bh), (x0 + x, y0 + bh + int(px * 0.3)), _BLACK, max(1, _thick(px) - 1))
        tw = _text_width(text, px * 0.85)
        _put(block, text, (int(np.clip(x0 + x - tw / 2, 0, width - tw)), y0 + bh + int(px * 1.35)), px * 0.85)
    label = "depth change by the alignment: aligned / unaligned - 1 (red = deeper)"
    text, size = _fit(label, px * 0.9, width - 4)
    _put(block, text, ((width - _text_width(text, size)) // 2, y0 + bh + int(px * 2.7)), size)
    return block, label, (x0, y0, bw, bh)


def _mark_seams(img: np.ndarray, seams: np.ndarray, color: tuple[int, int, int], *, full: bool) -> np.ndarray:
    """Seam pixels shown on a panel: dotted along their whole length (``full``), else only as short ticks at the
    panel's top and bottom edges, so that the depth at the seam itself stays visible."""
    out = img.copy()
    h, w = seams.shape
    if full:
        yy, xx = np.mgrid[:h, :w]
        dots = seams & ((yy + xx) // 3 % 3 == 0)
        out[dots] = color
        return out
    tick = max(8, h // 12)
    for x in np.flatnonzero(seams.any(axis=0)):
        rows = np.flatnonzero(seams[:, x])
        for ys in (slice(max(0, rows[0] - tick), rows[0]), slice(rows[-1] + 1, rows[-1] + 1 + tick)):
            out[ys, max(0, x - 2):x + 3] = color
    return out


def align_figure(rgb: np.ndarray, before: Any, after: Any, dominant: np.ndarray, *, seam_before: float,
                 seam_after: float, seam_gt: Optional[float] = None, name: str = "", note: str = "",
                 align: str = "overlap") -> Figure:
    """The same frame merged without and with per-patch scale alignment: a 2 x 2 grid of the image with the patch
    layout, the log-ratio of the two merges (where alignment moved the depth, on a diverging colour map in percent),
    and the two depth maps on one colour scale (bars in metres), the seam metric (``seam_before`` / ``seam_after``,
    ``seam_gt`` the ground truth's) in their titles. ``before`` / ``after``: objects with ``depth``, ``valid`` and
    ``layout`` (a ``DepthPrediction``); ``dominant`` (H, W) the layout's dominant patch (where the seams are:
    ticks at the depth panels' edges, dotted over the log-ratio); ``note`` ends the figure's title."""
    d0, v0 = np.asarray(before.depth, np.float32), np.asarray(before.valid, bool)
    d1, v1 = np.asarray(after.depth, np.float32), np.asarray(after.valid, bool)
    h0, w0 = d0.shape
    sc = _enlarge_factor(w0)
    w = w0 * sc
    px = _font(w)
    seams = _up(seam_mask(dominant), sc)
    inv_range = inverse_depth_range(d0, v0) or (1 / 80.0, 1.0)
    depth_bar, depth_label, depth_box = _bar(w, px, "depth", inv_range)
    both = v0 & v1
    ratio = np.zeros_like(d0)
    ratio[both] = np.log(np.maximum(d1[both], 1e-6) / np.maximum(d0[both], 1e-6))
    ratio_bar, ratio_label, ratio_box = _ratio_bar(w, px, RATIO_MAX)
    below = max(depth_bar.shape[0], ratio_bar.shape[0])
    gt_text = "" if seam_gt is None else f"; ground truth {seam_gt:.2f}"
    lay, colors = _layout_image(_up(rgb, sc), before.layout, px, scale=sc)
    n = len(colors)
    lay_title = f"image ({name}): its {n} {before.layout.method} patches, outlined and numbered"
    changed = float(np.median(np.abs(ratio[both]))) if both.any() else float("nan")
    ratio_img = hatch(_mark_seams(_up(_diverging(ratio, RATIO_MAX), sc), seams, (0, 0, 0), full=True), ~_up(both, sc))
    ratio_title = f"log-ratio aligned / unaligned (median |change| {100 * changed:.1f}%); dotted = seams"
    seam_color = (0, 200, 255)
    none_img = _mark_seams(_depth_image(d0, v0, inv_range, scale=sc), seams, seam_color, full=False)
    align_img = _mark_seams(_depth_image(d1, v1, inv_range, scale=sc), seams, seam_color, full=False)
    none_title = f"without alignment (align='none'): seam {seam_before:.2f}{gt_text}"
    align_title = f"with alignment (align='{align}'): seam {seam_after:.2f}{gt_text}"
    note_block = _legend(w, below, px * 0.9, ["Seam metric: log-depth jump across the seams over the steps",
                                              "beside them; ~1 = no rougher than the scene; lower is better."])
    specs = [[(none_img, none_title, depth_bar, "depth", "none", depth_box, depth_label),
              (align_img, align_title, depth_bar, "depth", align, depth_box, depth_label)],
             [(lay, lay_title, note_block, "layout", None, None, None),
              (ratio_img, ratio_title, ratio_bar, "ratio", None, ratio_box, ratio_label)]]
    lines = max(len(_title_lines(t, px, w - 8)) for row in specs for _, t, *_ in row)
    strip = _strip(px, lines)
    cells = [[_cell(img, t, px, under, below, lines) for img, t, under, *_ in row] for row in specs]
    gap = max(4, px // 2)
    grid, origins = _grid(cells, gap)
    title = f"per-patch scale alignment, frame {name}: seam {seam_before:.2f} -> {seam_after:.2f}" + \
        (f" ({note})" if note else "")
    head = int(px * 2.4)
    image = np.full((grid.shape[0] + head, grid.shape[1], 3), 255, np.uint8)
    _put(image, title, (gap + 4, int(head * 0.75)), px * 1.3, width=grid.shape[1] - 2 * gap)
    image[head:] = grid
    panels = []
    for row, row_origin in zip(specs, origins):
        for (_, t, _, kind, method, bar_box, bar_label), (x, y) in zip(row, row_origin):
            y += head
            bar = None if bar_box is None else (x + bar_box[0], y + strip + h0 * sc + bar_box[1], bar_box[2], bar_box[3])
            panels.append(Panel(t, kind, (x, y + strip, w, h0 * sc), bar, bar_label, tuple(colors) if kind == "layout"
                                else (), method, sc))
    return Figure(image, title, panels)
