"""Full vs Crop vs Warp (vs Undistort): run several PatchWrapper configurations of one model over a data set and
score them.

Each method is scored on the common pixels every configuration predicts (the paper's protocol) and on
its own valid pixels, over the whole image and per third (left, centre, right: the paper's table 2).
Items of any camera (``"camera"``: a ``patchwrap.cameras`` camera, e.g. from ``ManifestDataset``; ``"K"`` alone
is a pinhole) are predicted through that camera; each prediction is compared like with like, turned into
the ground truth's ``"depth_kind"`` ("z" or "distance", ``metrics.to_depth_kind``: z is undefined past 90
degrees off axis and not scored there). For a non-pinhole camera the regions are the off-axis angle bins
(0-30-60-90-100 degrees: ``metrics.angle_bins``) instead of the thirds, and since methods cover very
different parts of a wide field of view (``undistort`` sees only its central cone) the report gives each
method's scored pixels and their share of the ground truth beside its errors.
Beside AbsRel and d1 the report gives the seam metric (``metrics.seam_score``, issue 14) of each patch method on
its own valid pixels inside the crop, with the seams where its layout's dominant patch changes
(``patchwrap.merging.geometry.dominant_patch``), and the same seams scored on the ground truth as the
reference where that is dense (at least ``DENSE_GROUND_TRUTH`` of the pixels: NYU, rendered depth; not LiDAR).
Per-image results are appended to ``per_image.jsonl`` as they are computed, so an interrupted run
continues where it stopped; the report (``report.md``, ``summary.json``, ``per_image.csv``) is made from
that file. ``run.json`` beside it holds the run's fingerprint (``run_fingerprint``: methods, each wrapper's
settings, constraints, adapter and model class, the data set's folders and item names, the scoring options,
and what the caller adds, e.g. the CLI's model factory and checkpoint files): a run resumes only into a
folder whose fingerprint is its own, otherwise ``evaluate`` refuses (``RunMismatchError``) unless
``force=True``, which discards the old results.
"""

from __future__ import annotations

import csv
import inspect
import io
import json
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np

from patchwrap.data.io import atomic_write, write_image, write_json
from patchwrap.merging.geometry import dominant_patch
from patchwrap.validation import check_image
from patchwrap.wrapper import PatchWrapper

from .figures import eval_figure, figure_filename
from .metrics import (
    METRIC_KEYS,
    aggregate,
    angle_bins,
    crop_mask,
    depth_metrics,
    region_masks,
    scored_pixels,
    seam_score,
    to_depth_kind,
)

__all__ = ["evaluate", "render_report", "describe_run", "run_fingerprint", "RunMismatchError", "REGIONS", "LOG_FILE", "RUN_FILE",
           "DENSE_GROUND_TRUTH"]

REGIONS = ("all", "left", "centre", "right")
#: the regions of a pinhole image (``REGIONS`` after "all"); other cameras have ``metrics.angle_bins`` instead
THIRDS = REGIONS[1:]
TABLE_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "d1", "d2", "d3")
LOG_FILE = "per_image.jsonl"
RUN_FILE = "run.json"
#: the share of the (cropped, seen) pixels with ground truth from which it counts as dense: the seam metric's
#: reference needs depth on both sides of a seam (NYU's Kinect ~70% and rendered depth pass; KITTI's LiDAR ~20% not)
DENSE_GROUND_TRUTH = 0.5
#: wrapper settings that say how a run computes, not what: they may change between a run and its resumption
_EXECUTION_SETTINGS = {"batch_size"}


class RunMismatchError(ValueError):
    """``out_dir`` holds per-image results of a different evaluation (its ``run.json`` differs)."""


def _qualname(obj: Any) -> str:
    """``module.Qualname`` of a class or function, else of the object's class (stable across processes)."""
    target = obj if isinstance(obj, type) or inspect.isfunction(obj) or inspect.ismethod(obj) else type(obj)
    return f"{getattr(target, '__module__', '?')}.{getattr(target, '__qualname__', type(target).__name__)}"


def _wrapper_fingerprint(wrapper: Any) -> dict[str, Any]:
    settings = getattr(wrapper, "settings", None)
    if settings is None:  # a duck-typed wrapper: its class is all there is to see
        return {"type": _qualname(wrapper)}
    fields = settings.model_dump(exclude=_EXECUTION_SETTINGS)
    if callable(fields.get("weight")):
        fields["weight"] = _qualname(fields["weight"])
    adapter = wrapper.model
    inner = getattr(adapter, "model", None)
    return {"settings": fields, "constraints": wrapper.constraints.model_dump(mode="json"),
            "adapter": _qualname(adapter), "model": None if inner is None else _qualname(inner)}


def _dataset_fingerprint(dataset: Any) -> dict[str, Any]:
    own = getattr(dataset, "fingerprint", None)
    if callable(own):  # patchwrap.evals.datasets: type, folders, count and names
        return dict(own())
    if isinstance(dataset, (list, tuple)) and all(isinstance(item, Mapping) for item in dataset):
        names = [str(item["name"]) for item in dataset]  # in memory already: names cost nothing
        out: dict[str, Any] = {"count": len(names), "names": names}
        cameras = {}
        for item in dataset:  # items that carry a camera: which cameras and depth kinds (cheap: no pixels)
            cam = item.get("camera")
            if cam is not None:
                d = cam.to_dict() if hasattr(cam, "to_dict") else dict(cam)
                d["mask"] = getattr(cam, "mask", None) is not None
                d["depth_kind"] = item.get("depth_kind")
                cameras[json.dumps(d, sort_keys=True, default=str)] = d
        if cameras:
            out["cameras"] = list(cameras.values())
        return out
    # anything else would have to load every item to name it: its class and size
    return {"type": _qualname(dataset), "count": len(dataset) if hasattr(dataset, "__len__") else None}


def run_fingerprint(
    wrappers: Mapping[str, Any],
    dataset: Any,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    crop: Optional[str] = None,
    extra: Optional[Mapping[str, Any]] = None,
) -> dict[str, Any]:
    """What an evaluation computes, as JSON data (``run.json``): the methods; per wrapper its settings
    (but ``batch_size``), the constraints it plans with now, its adapter and model class; the data set (its
    ``fingerprint()``, else the items' names and count); the scoring options; ``extra`` (what the caller
    knows beyond the objects: the CLI adds the model factory, the adapter name and checkpoint files).
    ``dataset`` is read for its ``fingerprint()`` or, a list of items, for their names; it is never iterated
    otherwise (a generator: pass the list of its items)."""
    fp = {
        "methods": sorted(wrappers),
        "wrappers": {name: _wrapper_fingerprint(w) for name, w in wrappers.items()},
        "dataset": _dataset_fingerprint(dataset),
        "options": {"min_depth": min_depth, "max_depth": max_depth, "crop": crop},
        "extra": dict(extra or {}),
    }
    return json.loads(json.dumps(fp, default=str))  # the form it takes once read back from run.json


def _short(value: Any, limit: int = 80) -> str:
    text = json.dumps(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _changes(old: Any, new: Any, key: str = "") -> list[str]:
    """Dotted keys whose values differ between two fingerprints, each with its old and new value."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            sub = f"{key}.{k}" if key else k
            if k not in old:
                out.append(f"{sub}: (absent) -> {_short(new[k])}")
            elif k not in new:
                out.append(f"{sub}: {_short(old[k])} -> (absent)")
            else:
                out += _changes(old[k], new[k], sub)
        return out
    if old == new:
        return []
    if isinstance(old, list) and isinstance(new, list) and len(old) + len(new) > 8:
        added, removed = [v for v in new if v not in old], [v for v in old if v not in new]
        return [f"{key}: {len(old)} -> {len(new)} entries (added {_short(added, 60)}, removed {_short(removed, 60)})"]
    return [f"{key}: {_short(old)} -> {_short(new)}"]


def _check_resume(out: Path, fingerprint: dict[str, Any], done: Mapping[str, Any]) -> None:
    """Refuse to reuse ``done`` (rows of ``out``'s log) unless ``out``'s ``run.json`` is this fingerprint."""
    if not done:
        return  # nothing to reuse
    run_path = out / RUN_FILE
    advice = ("pass --force (patchwrap eval) or force=True (evaluate) to discard them and evaluate afresh, "
              "or choose another --out / out_dir")
    if not run_path.is_file():
        raise RunMismatchError(f"{out / LOG_FILE} holds {len(done)} per-image results but no {RUN_FILE} says what "
                               f"computed them; {advice}")
    try:
        old = json.loads(run_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RunMismatchError(f"cannot read {run_path} ({exc}); {advice}") from None
    changes = _changes(old, fingerprint)
    if changes:
        listed = "; ".join(changes[:8]) + (f"; and {len(changes) - 8} more" if len(changes) > 8 else "")
        raise RunMismatchError(f"{out / LOG_FILE} holds {len(done)} per-image results of a different evaluation "
                               f"(what changed since {RUN_FILE}: {listed}); {advice}")


def _score(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, regions: Optional[Mapping[str, Any]] = None,
           **opts: Any) -> dict[str, dict[str, float]]:
    if regions is None:
        regions = {"all": None, **region_masks(gt.shape)}
    return {name: depth_metrics(pred, gt, mask, region=r, **opts) for name, r in regions.items()}


class _Scored:
    """A prediction as scored: depth of the ground truth's kind, its valid mask, and the layout it came from."""

    def __init__(self, depth: np.ndarray, valid: np.ndarray, layout: Any, depth_kind: str) -> None:
        self.depth, self.valid, self.layout, self.depth_kind = depth, valid, layout, depth_kind


def _item_camera(item: Mapping[str, Any], shape: tuple[int, int]) -> Any:
    """The item's ``patchwrap.cameras`` camera (``"camera"``), or None for an item with a K only."""
    cam = item.get("camera")
    if cam is None:
        return None
    from patchwrap.cameras import as_camera

    return as_camera(cam, shape, f"item {item.get('name')!r}: camera")


def _camera_argument(item: Mapping[str, Any], camera: Any) -> Any:
    """What ``predict`` gets: the item's K where it is a plain pinhole (so pinhole evaluations run exactly as
    they always did), else its camera (distorted, wide, masked)."""
    if "K" in item and (camera is None or (camera.is_pinhole and camera.mask is None)):
        return item["K"]
    return camera


def _like_with_like(pred: Any, gt_kind: str, camera: Any, K: Any, shape: tuple[int, int]) -> _Scored:
    """``pred`` (a DepthPrediction) as depth of the ground truth's kind (``metrics.to_depth_kind``)."""
    depth, valid = np.asarray(pred.depth, np.float32), np.asarray(pred.valid, bool)
    kind = getattr(pred, "depth_kind", "z") or "z"
    if kind != gt_kind:
        if camera is None:
            from patchwrap.cameras import Pinhole

            camera = Pinhole.from_matrix(K, shape)
        depth, valid = to_depth_kind(depth, valid, camera, kind, gt_kind)
    return _Scored(depth, valid, pred.layout, gt_kind)


def _finite(value: float) -> Optional[float]:
    """A float for JSON: None where it is NaN (no seam, or not computed)."""
    return float(value) if np.isfinite(value) else None


def _seams(scored: _Scored, wrapper: Any, gt: np.ndarray, truth: np.ndarray, inside: np.ndarray, dense: bool
           ) -> dict[str, Optional[float]]:
    """The seam metric of one method's prediction on its own valid pixels ``inside`` (the crop and what the camera
    sees) and, where the ground truth is ``dense``, of the ground truth on its scored pixels ``truth``: both
    with the seams of the method's layout (its dominant patch, for the wrapper's merge weight). None: no
    seam (one patch) or not computed."""
    layout = scored.layout
    if layout is None or len(getattr(layout, "patches", ())) < 2:
        return {"prediction": None, "ground_truth": None}
    weight = getattr(getattr(wrapper, "settings", None), "weight", "gaussian")
    dominant = dominant_patch(layout, weight=weight).cpu().numpy()
    return {"prediction": _finite(seam_score(scored.depth, scored.valid & inside, dominant)),
            "ground_truth": _finite(seam_score(gt, truth, dominant)) if dense else None}


def _done(path: Path) -> dict[str, dict]:
    """Per-image results already computed (a half-written last line from a crash is ignored)."""
    done: dict[str, dict] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[row["name"]] = row
    return done


def _ends_mid_line(path: Path) -> bool:
    if not path.is_file() or not path.stat().st_size:
        return False
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) != b"\n"


def evaluate(
    wrappers: Mapping[str, PatchWrapper],
    dataset: Iterable[Mapping[str, Any]],
    out_dir: os.PathLike | str,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    crop: Optional[str] = None,
    figures: int = 2,
    progress: bool = True,
    force: bool = False,
    fingerprint_extra: Optional[Mapping[str, Any]] = None,
) -> dict[str, Any]:
    """Score every configuration in ``wrappers`` (name -> PatchWrapper) on ``dataset``; returns the summary.

    ``crop`` is a standard evaluation crop (``patchwrap.evals.metrics.crop_mask``); ``figures`` how many images get a
    qualitative figure. Results land in ``out_dir`` (see the module docstring). Rows already in its
    ``per_image.jsonl`` are reused only when its ``run.json`` equals this run's fingerprint (``run_fingerprint``,
    with ``fingerprint_extra`` for what the objects do not show, such as checkpoint files); otherwise
    ``RunMismatchError`` (a ValueError) names what changed. ``force=True`` discards the old results instead.
    """
    if not wrappers:
        raise ValueError("wrappers must name at least one PatchWrapper configuration")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / LOG_FILE
    opts = dict(min_depth=min_depth, max_depth=max_depth, crop=crop)
    items = list(dataset) if not hasattr(dataset, "__len__") else dataset
    fingerprint = run_fingerprint(wrappers, dataset if callable(getattr(dataset, "fingerprint", None)) else items,
                                  **opts, extra=fingerprint_extra)
    if force:
        for old in (log_path, *out.glob("figure_[0-9][0-9][0-9]*.png")):
            old.unlink(missing_ok=True)
    done = _done(log_path)
    _check_resume(out, fingerprint, done)
    write_json(out / RUN_FILE, fingerprint)
    from tqdm import tqdm

    t0 = time.perf_counter()
    cut = _ends_mid_line(log_path)
    with open(log_path, "a") as log:
        if cut:
            log.write("\n")  # a line cut by a crash stays on its own line (ignored), not glued to the next row
        for i, item in enumerate(tqdm(items, desc="evaluate", unit="image", disable=not progress)):
            name = item["name"]
            if name in done:
                continue
            gt = np.asarray(item["depth"], np.float32)
            camera = _item_camera(item, gt.shape)
            wide = camera is not None and not camera.is_pinhole
            gt_kind = item.get("depth_kind") or (camera.default_depth_kind if camera is not None else "z")
            given = _camera_argument(item, camera)
            preds, seconds = {}, {}
            for method, wrapper in wrappers.items():
                s = time.perf_counter()
                preds[method] = wrapper.predict(item["image"], given)
                seconds[method] = time.perf_counter() - s
            scored = {m: _like_with_like(p, gt_kind, camera, item.get("K"), gt.shape) for m, p in preds.items()}
            common = np.logical_and.reduce([p.valid for p in scored.values()])
            regions = {"all": None, **(angle_bins(camera) if wide else region_masks(gt.shape))}
            sees = camera.valid_mask() if camera is not None and (wide or camera.mask is not None) else None
            truth = scored_pixels(np.ones_like(gt), gt, np.ones(gt.shape, bool) if sees is None else sees, **opts)
            inside = crop_mask(gt.shape, crop) if sees is None else crop_mask(gt.shape, crop) & sees
            density = float(truth.sum() / max(int(inside.sum()), 1))
            row = {"name": name, "common": {}, "own": {}, "seconds": seconds,
                   "layout": {m: p.layout.describe() for m, p in preds.items()},
                   "camera": "pinhole" if camera is None else camera.model, "depth_kind": gt_kind,
                   "pixels": {"ground_truth": int(truth.sum()),
                              "image": int(gt.size if sees is None else sees.sum()),
                              "predicted": {m: int(p.valid.sum()) for m, p in scored.items()}},
                   "seam": {"ground_truth_density": density, "dense": density >= DENSE_GROUND_TRUTH,
                            "methods": {m: _seams(p, wrappers[m], gt, truth, inside, density >= DENSE_GROUND_TRUTH)
                                        for m, p in scored.items()}}}
            for method, p in scored.items():
                row["common"][method] = _score(p.depth, gt, common, regions, **opts)
                row["own"][method] = _score(p.depth, gt, p.valid, regions, **opts)
            log.write(json.dumps(row) + "\n")
            log.flush()
            os.fsync(log.fileno())
            done[name] = row
            if i < figures:
                _figure(out / figure_filename(i, name), item, scored, gt, opts, camera)
    summary = render_report(list(done.values()), out, list(wrappers), run=fingerprint)
    summary["seconds"] = time.perf_counter() - t0
    return summary


def _same_or_each(values: Mapping[str, Any]) -> str:
    """One value when every method has it, else ``method: value`` for each."""
    distinct = {json.dumps(v, sort_keys=True, default=str) for v in values.values()}
    if len(distinct) == 1:
        return str(next(iter(values.values())))
    return "; ".join(f"{m}: {v}" for m, v in values.items())


def _checkpoint_text(stamp: Any) -> str:
    if not stamp:
        return "none (the model factory's own weights)"
    if isinstance(stamp, Mapping):
        size = stamp.get("size")
        return f"{stamp.get('path')}" + (f" ({size / 2**20:.1f} MiB)" if isinstance(size, (int, float)) else "")
    return str(stamp)


def describe_run(run: Optional[Mapping[str, Any]], methods: Sequence[str], date: Optional[str] = None) -> dict[str, str]:
    """What was evaluated, in words, from a run fingerprint (``run_fingerprint``): model, adapter, checkpoint,
    data, crop, depth range, methods and the report's date (UTC). Keys are the report's header labels."""
    run = run or {}
    wrappers = run.get("wrappers", {})
    extra = run.get("extra", {}) or {}
    options = run.get("options", {})
    out: dict[str, str] = {}
    models = {m: wrappers.get(m, {}).get("model") or wrappers.get(m, {}).get("type") or "?" for m in methods}
    model = _same_or_each(models)
    if extra.get("model_factory"):
        model += f" (factory {extra['model_factory']})"
    out["Model"] = model
    adapters = {m: wrappers.get(m, {}).get("adapter", "?") for m in methods}
    adapter = _same_or_each(adapters)
    if extra.get("adapter"):
        adapter += f" (--adapter {extra['adapter']})"
    out["Adapter"] = adapter
    if "checkpoints" in extra or "checkpoint" in extra:
        stamps = extra.get("checkpoints") or {m: extra.get("checkpoint") for m in methods}
        out["Checkpoint"] = _same_or_each({m: _checkpoint_text(stamps.get(m)) for m in methods})
    else:
        out["Checkpoint"] = "not recorded (the caller gave no fingerprint_extra)"
    data = run.get("dataset", {})
    where = next((str(data[k]) for k in ("manifest", "root", "raw_root") if data.get(k)), None)
    names = data.get("names") or []
    shown = ", ".join(map(str, names[:3])) + (", ..." if len(names) > 3 else "")
    kind = data.get("type", "in-memory items")
    out["Data"] = (f"{kind}" + (f" at {where}" if where else "") + f", {data.get('count', len(names))} images"
                   + (f" ({shown})" if shown else ""))
    crop = options.get("crop")
    out["Crop"] = crop if crop else "none (every pixel with ground truth)"
    lo, hi = options.get("min_depth"), options.get("max_depth")
    out["Depth range"] = f"{lo:g} m to {hi:g} m (ground truth outside is not scored)" if lo is not None else "?"
    described = []
    for m in methods:
        st = wrappers.get(m, {}).get("settings", {})
        bits = [] if st.get("method", m) == m else [str(st.get("method"))]
        if st.get("patch_size"):
            bits.append("patches {}x{}".format(*st["patch_size"]))
        if st.get("num_patches"):
            bits.append(f"{st['num_patches']} patches")
        if st.get("focal"):
            bits.append(f"f'={st['focal']:g}")
        described.append(f"{m} ({', '.join(bits)})" if bits else m)
    out["Methods"] = ", ".join(described)
    out["Date"] = date or time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    return out


def _regions(rows: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> list[str]:
    """Every region the rows score, in order: "all", the thirds, then the angle bins (by their lower edge)."""
    seen: list[str] = []
    for r in rows:
        for m in methods:
            for reg in r["own"].get(m, {}):
                if reg not in seen:
                    seen.append(reg)
    angles = sorted((reg for reg in seen if reg.endswith(" deg")), key=lambda n: float(n.split("-")[0]))
    return [reg for reg in REGIONS if reg in seen] + [reg for reg in seen if reg not in REGIONS and
                                                      reg not in angles] + angles


def _coverage(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], methods: Sequence[str]
              ) -> dict[str, dict[str, Any]]:
    """Per method: the pixels it scores (own), the ground-truth pixels there are, the share it scores, and the
    share of the image's valid pixels it predicts (rows of earlier versions without pixel counts: None)."""
    counted = [r for r in rows if isinstance(r.get("pixels"), Mapping)]
    truth = sum(r["pixels"]["ground_truth"] for r in counted)
    image = sum(r["pixels"]["image"] for r in counted)
    out = {}
    for m in methods:
        scored = summary["own"][m]["all"]["pixels"]
        predicted = sum(r["pixels"]["predicted"].get(m, 0) for r in counted)
        out[m] = {"scored_pixels": scored, "ground_truth_pixels": truth if counted else None,
                  "share_of_ground_truth": scored / truth if counted and truth else None,
                  "predicted_share_of_image": predicted / image if counted and image else None}
    return out


def _seam_summary(rows: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per method the median seam metric over the images that have one (``prediction``), and over the images with
    dense ground truth that of the ground truth with the same seams (``ground_truth``, the reference); None
    where no image has it. A median: one frame whose ground truth is flat across a seam can score in the hundreds.
    Rows of earlier versions without seams count as images without."""
    seams = [r["seam"] for r in rows if isinstance(r.get("seam"), Mapping)]
    dense = sum(bool(s["dense"]) for s in seams)
    out: dict[str, Any] = {"dense_images": dense, "sparse_images": len(seams) - dense,
                           "max_ground_truth_density": max((s["ground_truth_density"] for s in seams), default=None),
                           "methods": {}}
    for m in methods:
        per = [s["methods"][m] for s in seams if m in s["methods"]]
        pred = [v["prediction"] for v in per if v["prediction"] is not None]
        ref = [v["ground_truth"] for v in per if v["ground_truth"] is not None]
        out["methods"][m] = {"prediction": float(np.median(pred)) if pred else None, "images": len(pred),
                             "ground_truth": float(np.median(ref)) if ref else None, "reference_images": len(ref)}
    return out


def _seam_text(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.2f}"


def _share(v: Optional[float]) -> str:
    return "?" if v is None else f"{100 * v:.1f}%"


def _cell(a: Mapping[str, Any], pixels: bool = False) -> str:
    if not a.get("pixels"):
        return "-"
    return f"{a['abs_rel']:.4f} / {a['d1']:.4f}" + (f" ({a['pixels']})" if pixels else "")


def render_report(rows: Sequence[Mapping[str, Any]], out: Path, methods: Sequence[str], *,
                  run: Optional[Mapping[str, Any]] = None, date: Optional[str] = None) -> dict[str, Any]:
    """Write ``report.md``, ``summary.json`` and ``per_image.csv`` from per-image rows; returns the summary.

    ``run`` (the run fingerprint, ``run_fingerprint``; by default ``out``'s ``run.json`` if there is one) names
    what was evaluated: the report's header and summary's ``"run"`` (``describe_run``), dated ``date`` (default:
    now, UTC). ``summary["coverage"]`` gives per method the pixels it scores and their share of the ground
    truth; regions are the thirds of pinhole images and the off-axis angle bins of other cameras (a region
    is averaged over the images that have it)."""
    if run is None and (out / RUN_FILE).is_file():
        try:
            run = json.loads((out / RUN_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            run = None
    header = describe_run(run, methods, date)
    rows = sorted(rows, key=lambda r: r["name"])
    regions = _regions(rows, methods)
    summary: dict[str, Any] = {"images": len(rows), "methods": list(methods), "run": header, "common": {}, "own": {}}
    for pixels in ("common", "own"):
        for m in methods:
            summary[pixels][m] = {reg: aggregate([r[pixels][m][reg] for r in rows if reg in r[pixels][m]])
                                  for reg in regions}
    summary["coverage"] = _coverage(rows, summary, methods)
    summary["seam"] = _seam_summary(rows, methods)
    kinds = sorted({str(r.get("depth_kind", "z")) for r in rows})
    cameras = sorted({str(r.get("camera", "pinhole")) for r in rows})
    summary["depth_kinds"], summary["cameras"] = kinds, cameras
    write_json(out / "summary.json", summary)
    lines = [f"# Evaluation on {len(rows)} image{'s' if len(rows) != 1 else ''}", "",
             *(f"- {k}: {v}" for k, v in header.items())]
    if cameras != ["pinhole"] or kinds != ["z"]:
        lines.append(f"- Cameras: {', '.join(cameras)}; ground truth: {', '.join(kinds)} (" +
                     "; ".join({"z": "z = z-depth", "distance": "distance = along each pixel's ray"}.get(k, k)
                               for k in kinds)
                     + "), every prediction converted to it")
    lines += ["", "Common pixels (every method predicts them), whole image:", "",
              "| method | " + " | ".join(TABLE_KEYS) + " | seam | seam (GT) | pixels |",
              "|---" * (len(TABLE_KEYS) + 4) + "|"]
    seam = summary["seam"]
    for m in methods:
        a, s = summary["common"][m]["all"], seam["methods"][m]
        lines.append(f"| {m} | " + " | ".join(f"{a[k]:.4f}" for k in TABLE_KEYS)
                     + f" | {_seam_text(s['prediction'])} | {_seam_text(s['ground_truth'])} | {a['pixels']} |")
    lines += ["", "seam: the seam metric (`metrics.seam_score`), the jump in log depth across the seams of the method's "
              "patches over the steps beside them, on its own valid pixels; about 1: no rougher than the surface "
              "around, lower is better; - = no seam (one patch, e.g. full)."]
    if seam["dense_images"]:
        lines.append(f"seam (GT): the same seams on the ground truth, the reference (real scenes have edges too), "
                     f"over the {seam['dense_images']} image(s) with dense ground truth"
                     + (f"; skipped on {seam['sparse_images']} with sparse ground truth." if seam["sparse_images"]
                        else "."))
    elif seam["sparse_images"]:
        lines.append(f"seam (GT): not computed: the ground truth is sparse (at most "
                     f"{_share(seam['max_ground_truth_density'])} of the pixels, under {_share(DENSE_GROUND_TRUTH)}; "
                     "LiDAR), and a seam's reference needs depth on both sides of it.")
    thirds = [reg for reg in THIRDS if reg in regions]
    if thirds:
        lines += ["", "By image thirds, common pixels (abs_rel / d1):", "",
                  "| method | " + " | ".join(thirds) + " |", "|---" * (len(thirds) + 1) + "|"]
        for m in methods:
            c = summary["common"][m]
            lines.append(f"| {m} | " + " | ".join(f"{c[r]['abs_rel']:.4f} / {c[r]['d1']:.4f}" for r in thirds) + " |")
    angles = [reg for reg in regions if reg.endswith(" deg")]
    if angles:
        lines += ["", "By off-axis angle (degrees from the optical axis; non-pinhole cameras), abs_rel / d1 "
                  "(pixels scored); - = no pixel:", ""]
        for pixels, what in (("common", "common pixels"), ("own", "each method on its own pixels")):
            lines += [f"| method, {what} | " + " | ".join(angles) + " |", "|---" * (len(angles) + 1) + "|"]
            for m in methods:
                c = summary[pixels][m]
                lines.append(f"| {m} | " + " | ".join(_cell(c[r], pixels=True) for r in angles) + " |")
            lines.append("")
        lines.pop()
    lines += ["", "Each method on its own valid pixels, whole image (pixels: scored; share of ground truth: of "
              "the pixels with ground truth in range; predicted: share of the image's valid pixels with a "
              "prediction):", "",
              "| method | abs_rel | rmse | d1 | pixels | share of ground truth | predicted |", "|---" * 7 + "|"]
    for m in methods:
        a, cov = summary["own"][m]["all"], summary["coverage"][m]
        lines.append(f"| {m} | {a['abs_rel']:.4f} | {a['rmse']:.4f} | {a['d1']:.4f} | {a['pixels']} | "
                     f"{_share(cov['share_of_ground_truth'])} | {_share(cov['predicted_share_of_image'])} |")
    text = "\n".join(lines) + "\n"
    atomic_write(out / "report.md", lambda tmp: Path(tmp).write_text(text))
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["image", "method", "pixels_set", *METRIC_KEYS, "pixels", "seam", "seam_ground_truth"])
    for r in rows:
        for m in methods:
            s = r.get("seam", {}).get("methods", {}).get(m, {})
            for pixels in ("common", "own"):
                a = r[pixels][m]["all"]
                writer.writerow([r["name"], m, pixels, *(a[k] for k in METRIC_KEYS), a["pixels"],
                                 *("" if s.get(k) is None else s[k] for k in ("prediction", "ground_truth"))])
    atomic_write(out / "per_image.csv", lambda tmp: Path(tmp).write_text(buf.getvalue()))
    summary["report"] = text
    return summary


def _figure(path: Path, item: Mapping[str, Any], preds: Mapping[str, Any], gt: np.ndarray,
            opts: Mapping[str, Any], camera: Any = None) -> None:
    """The qualitative figure of one image (``patchwrap.evals.figures.eval_figure``); ``preds`` as scored (the
    ground truth's depth kind)."""
    batch, _, _ = check_image(item["image"], "image")
    rgb = (batch[0].permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
    kind = next((p.depth_kind for p in preds.values()), "z")
    write_image(path, eval_figure(rgb, gt, preds, name=str(item["name"]), camera=camera, depth_kind=kind,
                                  **opts).image)
