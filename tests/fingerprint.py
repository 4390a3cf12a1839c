"""A fingerprint of many predictions through the public API, to show that a restructuring changes no result.

``python tests/fingerprint.py record FILE`` writes one SHA-256 per case (the bytes of every array a case returns)
with a few summary numbers; ``python tests/fingerprint.py check FILE`` recomputes them and lists every case whose
bytes moved, with its largest relative change. The cases cover every camera model (pinhole K, ``Intrinsics``,
``Pinhole``, OpenCV with and without distortion, Kannala-Brandt, MEI, equirectangular), every method (warp,
crop, full, undistort), every alignment, both depth kinds and the planning options, on the real frames of
``../shared/data``, plus ground truth into patches, the merge, training patches and the metrics.

Not a test (pytest does not collect it): bytes depend on the platform and the torch build. Run it on one
machine before and after a change.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

import patchwrap as pw

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
#: Where the arrays of each case are kept, to say how much a moved case moved (``record`` and ``check`` subfolders).
STORE = Path(os.environ.get("PATCHWRAP_FINGERPRINT_DIR", "/tmp/patchwrap-fingerprint"))


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _read_depth(path: Path, scale: float) -> np.ndarray:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / scale


def _manifest(name: str) -> list[dict[str, Any]]:
    return json.loads((DATA / name / "manifest.json").read_text())


def model(images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """A deterministic camera-aware stand-in: metric depth from colour, the patch's focal and position."""
    h, w = images.shape[-2:]
    ramp = torch.linspace(0.0, 1.0, w, dtype=images.dtype)[None, None, :]
    f = K[:, 0, 0, None, None] / 700.0
    return f * (2.0 + 6.0 * images.mean(1) + 0.8 * images[:, 0] + ramp) + 0.01 * K[:, 0, 2, None, None] / w


def make_model() -> Callable:
    """The CLI's factory for ``model``."""
    return model


def camera_less(images: torch.Tensor) -> torch.Tensor:
    """A one-argument model (images only)."""
    return 3.0 + 5.0 * images[:, 1] + images[:, 2] ** 2


def _arrays(value: Any, prefix: str = "") -> Iterator[tuple[str, np.ndarray]]:
    """Every array of a result, named, in a fixed order."""
    if value is None or isinstance(value, (str, bool, int, float)):
        yield prefix, np.asarray(json.dumps(value))
    elif isinstance(value, torch.Tensor):
        yield prefix, value.detach().cpu().numpy()
    elif isinstance(value, np.ndarray):
        yield prefix, value
    elif isinstance(value, dict):
        for k in sorted(value):
            yield from _arrays(value[k], f"{prefix}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _arrays(v, f"{prefix}[{i}]")
    elif hasattr(value, "__dataclass_fields__") or hasattr(value, "_fields"):
        names = value._fields if hasattr(value, "_fields") else list(value.__dataclass_fields__)
        for k in names:
            yield from _arrays(getattr(value, k), f"{prefix}.{k}")
    else:
        raise TypeError(f"{prefix}: cannot fingerprint a {type(value).__name__}")


def _layout(layout: Any) -> dict[str, Any]:
    return {"size": list(layout.patch_size), "method": layout.method, "coverage": float(layout.coverage),
            "K": np.stack([p.K for p in layout.patches]), "R": np.stack([p.R for p in layout.patches]),
            "centers": np.array([p.center for p in layout.patches], dtype=np.float64)}


def _prediction(pred: Any) -> dict[str, Any]:
    if isinstance(pred, list):
        return {"list": [_prediction(p) for p in pred]}
    out = {"depth": pred.depth, "valid": pred.valid, "coverage": pred.coverage, "spread": pred.spread,
           "kind": pred.depth_kind}
    layouts = pred.layout if isinstance(pred.layout, list) else [pred.layout]
    out["layouts"] = [_layout(lay) for lay in layouts]
    if pred.patch_scales is not None:
        scales = pred.patch_scales if isinstance(pred.patch_scales, list) else [pred.patch_scales]
        out["scales"] = [np.asarray(s.scales) for s in scales]
    return out


def cases() -> Iterator[tuple[str, Callable[[], Any]]]:
    kitti = _manifest("kitti_raw")[0]
    kitti_rgb = _read_rgb(DATA / "kitti_raw" / kitti["image"])
    kitti_gt = _read_depth(DATA / "kitti_raw" / kitti["depth"], kitti["depth_scale"])
    K_kitti = np.array(kitti["K"], dtype=np.float64)
    nus = {Path(m["image"]).stem: m for m in _manifest("nuscenes")}
    back = nus["CAM_BACK"]
    back_rgb = _read_rgb(DATA / "nuscenes" / back["image"])
    K_back = np.array(back["K"], dtype=np.float64)
    nyu = _manifest("nyu")[0]
    nyu_rgb = _read_rgb(DATA / "nyu" / nyu["image"])
    K_nyu = np.array(nyu["K"], dtype=np.float64)
    fish = _manifest("kitti360_fisheye")[0]
    fish_rgb = _read_rgb(DATA / "kitti360_fisheye" / fish["image"])[::2, ::2].copy()
    mei = pw.camera_from_dict(fish["camera"]).scaled(0.5)
    fish_gt = _read_depth(DATA / "kitti360_fisheye" / fish["depth"], fish["depth_scale"])
    pano = _manifest("matterport3d_erp")[0]
    pano_rgb = _read_rgb(DATA / "matterport3d_erp" / pano["image"])
    erp = pw.camera_from_dict(pano["camera"])
    pano_gt = _read_depth(DATA / "matterport3d_erp" / pano["depth"], pano["depth_scale"])
    H, W = back_rgb.shape[:2]
    fx, fy, cx, cy = K_back[0, 0], K_back[1, 1], K_back[0, 2], K_back[1, 2]
    opencv = pw.OpenCV(fx, fy, cx, cy, k1=-0.08, k2=0.02, p1=0.001, p2=-0.0005, width=W, height=H)
    opencv0 = pw.OpenCV(fx, fy, cx, cy, width=W, height=H)
    kb = pw.Fisheye(350.0, 350.0, 639.5, 399.5, k1=0.05, k2=-0.01, width=1280, height=800,
                    max_angle=np.radians(95))
    kb_rgb = np.ascontiguousarray(back_rgb[50:850, 160:1440])

    def predict(img, cam, **options):
        kind = options.pop("depth_kind", None)
        m = options.pop("model", model)
        return lambda: _prediction(pw.PatchWrapper(m, **options).predict(img, cam, depth_kind=kind))

    for method in ("warp", "crop", "full", "undistort"):
        for align in ("none", "overlap", "anchor"):
            yield f"kitti/{method}/{align}", predict(kitti_rgb, K_kitti, method=method, align=align)
    yield "kitti/warp/distance", predict(kitti_rgb, K_kitti, depth_kind="distance")
    yield "kitti/intrinsics", predict(kitti_rgb, pw.Intrinsics.from_matrix(K_kitti)
                                      if hasattr(pw.Intrinsics, "from_matrix") else K_kitti)
    yield "kitti/pinhole", predict(kitti_rgb, pw.Pinhole(K_kitti[0, 0], K_kitti[1, 1], K_kitti[0, 2], K_kitti[1, 2],
                                                         width=1242, height=375))
    yield "kitti/rows2", predict(kitti_rgb, K_kitti, rows=2)
    yield "kitti/padding", predict(kitti_rgb, K_kitti, padding=0.2)
    yield "kitti/paper", predict(kitti_rgb, K_kitti, rotation="paper", rows=2)
    yield "kitti/fixed", predict(kitti_rgb, K_kitti, patch_size=(256, 384), num_patches=5, focal=600.0)
    yield "kitti/uniform", predict(kitti_rgb, K_kitti, weight="uniform")
    yield "kitti/bf16", predict(kitti_rgb, K_kitti, dtype="bfloat16")
    yield "kitti/batch", predict(torch.from_numpy(np.stack([kitti_rgb, kitti_rgb[:, ::-1]])).permute(0, 3, 1, 2)
                                 .contiguous(), np.stack([K_kitti, K_kitti]))
    yield "list", predict([kitti_rgb, nyu_rgb], [K_kitti, K_nyu])
    render = pw.InputConstraints(render_focal=500.0, stride=32, aspect_range=(1.0, 2.0))
    yield "kitti/render_focal", predict(kitti_rgb, K_kitti, constraints=render)
    yield "kitti/render_focal/full", predict(kitti_rgb, K_kitti, constraints=render, method="full")
    yield "kitti/camera_less", predict(kitti_rgb, K_kitti, model=camera_less, constraints=render)
    yield "kitti/canonical", predict(kitti_rgb, K_kitti, constraints=pw.InputConstraints(
        canonical_focal=1000.0, input_size=(480, 640)))
    yield "nyu/warp", predict(nyu_rgb, K_nyu)
    yield "nyu/crop/overlap", predict(nyu_rgb, K_nyu, method="crop", align="overlap")
    yield "back/warp", predict(back_rgb, K_back)
    yield "back/undistort", predict(back_rgb, K_back, method="undistort")
    for method in ("warp", "crop", "full", "undistort"):
        yield f"opencv/{method}", predict(back_rgb, opencv, method=method)
    yield "opencv0/warp", predict(back_rgb, opencv0)
    yield "opencv/overlap/distance", predict(back_rgb, opencv, align="overlap", depth_kind="distance")
    for method in ("warp", "undistort", "full"):
        yield f"kb/{method}", predict(kb_rgb, kb, method=method)
    yield "kb/anchor", predict(kb_rgb, kb, align="anchor")
    for method in ("warp", "undistort", "crop"):
        yield f"mei/{method}", predict(fish_rgb, mei, method=method)
    yield "mei/overlap/z", predict(fish_rgb, mei, align="overlap", depth_kind="z")
    yield "mei/down", predict(fish_rgb, mei, down=(0.1, 1.0, 0.0))
    for method in ("warp", "undistort", "full"):
        yield f"erp/{method}", predict(pano_rgb, erp, method=method)
    yield "erp/anchor/z", predict(pano_rgb, erp, align="anchor", depth_kind="z")

    def plans():
        out = []
        for size, K in (((375, 1242), K_kitti), ((900, 1600), K_back), ((480, 640), K_nyu)):
            for options in ({}, {"rows": 2}, {"padding": 0.1}, {"method": "crop"}, {"num_patches": 7},
                            {"constraints": pw.InputConstraints(stride=14, pixel_budget=300_000)},
                            {"constraints": render}, {"rotation": "paper", "rows": 3}):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    out.append(_layout(pw.plan_layout(size, K, **options)))
        for cam in (mei, erp, kb, opencv):
            out.append(_layout(pw.plan_layout((cam.height, cam.width), cam)))
            out.append(_layout(pw.plan_layout((cam.height, cam.width), cam, padding=0.1)))
        return out

    yield "plans", plans

    def ground_truth():
        out = []
        for img, gt, cam in ((kitti_rgb, kitti_gt, K_kitti), (fish_rgb, fish_gt[::2, ::2], mei),
                             (pano_rgb, pano_gt, erp)):
            lay = pw.plan_layout(img.shape[:2], cam)
            t = torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255
            out.append({"patches": pw.extract_patches(t, [lay]), "mask": pw.patch_valid_mask(lay)})
            for sparse in ("auto", True, False):
                kind = "z" if cam is K_kitti else "distance"
                out.append(pw.extract_depth(torch.from_numpy(np.ascontiguousarray(gt)), lay, sparse=sparse,
                                            depth_kind=kind))
            if lay.patches[0].H is not None:  # coverage_mask takes homography layouts only
                out.append(pw.coverage_mask(lay))
        return out

    yield "ground_truth", ground_truth

    def merges():
        out = []
        lay = pw.plan_layout((375, 1242), K_kitti)
        n, (h, w) = len(lay.patches), lay.patch_size
        g = torch.Generator().manual_seed(0)
        depths = 5 + 20 * torch.rand(n, h, w, generator=g)
        for align in ("none", "overlap"):
            for kind in ("z", "distance"):
                out.append(pw.merge_patches(depths, lay, align=align, depth_kind=kind))
        lay = pw.plan_layout((erp.height, erp.width), erp)
        depths = 1 + 5 * torch.rand(len(lay.patches), *lay.patch_size, generator=g)
        out.append(pw.merge_patches(depths, lay))
        return out

    yield "merges", merges

    def training():
        from patchwrap.finetune.data import PatchDataset

        items = [{"image": kitti_rgb, "depth": kitti_gt, "K": K_kitti, "name": "kitti"},
                 {"image": fish_rgb, "depth": fish_gt[::2, ::2], "camera": mei, "depth_kind": "distance",
                  "name": "fish"}]
        out = []
        for method in ("warp", "crop"):
            ds = PatchDataset(items, method=method, patch_size=(192, 288), patches_per_image=3, seed=3,
                              focal=None if method == "crop" else 600.0)
            out.extend(ds[i] for i in range(len(ds)))
        return out

    yield "training", training

    def metrics():
        from patchwrap.evals.metrics import depth_metrics

        pred = pw.PatchWrapper(model).predict(kitti_rgb, K_kitti)
        return {k: float(v) for k, v in depth_metrics(pred.depth, kitti_gt, pred.valid, max_depth=80.0).items()}

    yield "metrics", metrics

    def demo():
        from patchwrap.evals.demo import load_demo_model

        net = load_demo_model()
        return [_prediction(pw.PatchWrapper(net, method=m).predict(kitti_rgb, K_kitti)) for m in ("warp", "crop")]

    yield "demo_model", demo

    def cli(args: list[str]) -> Callable[[], Any]:
        def run_cli():
            import tempfile

            from patchwrap.cli import main as cli_main

            sys.path.insert(0, str(Path(__file__).resolve().parent))
            with tempfile.TemporaryDirectory() as tmp:
                code = cli_main([*args, "--model", "fingerprint:make_model", "--out", tmp])
                files = sorted(Path(tmp).iterdir())
                out: dict[str, Any] = {"code": code}
                for f in files:
                    if f.suffix == ".npy":
                        out[f.name] = np.load(f)
                    elif f.name in ("summary.json", "per_image.jsonl"):
                        out[f.name] = _timeless(f.read_text())
                return out

        return run_cli

    yield "cli/predict/nuscenes", cli(["predict", str(DATA / "nuscenes")])
    yield "cli/predict/fisheye", cli(["predict", str(DATA / "kitti360_fisheye"), "--method", "undistort"])
    yield "cli/predict/K", cli(["predict", str(DATA / "kitti_raw" / kitti["image"]), "--K",
                                f"{K_kitti[0, 0]},{K_kitti[1, 1]},{K_kitti[0, 2]},{K_kitti[1, 2]}", "--align",
                                "overlap"])
    yield "cli/eval/kitti", cli(["eval", str(DATA / "kitti_raw"), "--methods", "full,crop,warp"])
    yield "cli/eval/erp", cli(["eval", str(DATA / "matterport3d_erp")])

    def camera_files():
        import tempfile

        texts = {
            "cameras.txt": "# COLMAP\n1 OPENCV 1600 900 800 801 799.5 449.5 -0.05 0.01 0.001 0.0002\n"
                           "2 SIMPLE_RADIAL 640 480 500 319.5 239.5 0.01\n",
            "ros.yaml": "image_width: 1600\nimage_height: 900\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                        "  data: [800, 0, 799.5, 0, 801, 449.5, 0, 0, 1]\ndistortion_model: plumb_bob\n"
                        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.05, 0.01, 0.001, 0.0002, 0]\n",
            "fish.yaml": "image_width: 1280\nimage_height: 800\ncamera_matrix: [[350, 0, 639.5], [0, 350, 399.5], [0, 0, 1]]\n"
                         "distortion_model: equidistant\ndistortion_coefficients: [0.05, -0.01, 0, 0]\n",
            "pw.json": json.dumps({"model": "mei", **{k: v for k, v in fish["camera"].items() if k != "model"}}),
        }
        out = []
        with tempfile.TemporaryDirectory() as tmp:
            for name, text in texts.items():
                (Path(tmp) / name).write_text(text)
                cam = pw.read_camera_file(Path(tmp) / name, camera_id=2 if name == "cameras.txt" else None)
                out.append([type(cam).__name__, cam.to_dict() if hasattr(cam, "to_dict") else repr(cam)])
        return out

    yield "camera_files", camera_files


def _timeless(text: str) -> Any:
    """JSON (or JSON lines) without the keys that hold times or dates."""
    def strip(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items()
                    if "second" not in k.lower() and k.lower() not in ("date", "time", "elapsed")}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v

    if text.lstrip().startswith("{") and "\n{" in text.strip():
        return [strip(json.loads(line)) for line in text.splitlines() if line.strip()]
    return strip(json.loads(text))


def _summary(arrays: list[tuple[str, np.ndarray]]) -> dict[str, Any]:
    h = hashlib.sha256()
    numeric = []
    for name, a in arrays:
        a = np.ascontiguousarray(a)
        h.update(name.encode())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
        if a.dtype.kind in "fiub" and a.size:
            numeric.append(float(np.asarray(a, dtype=np.float64).sum()))
    return {"sha256": h.hexdigest(), "arrays": len(arrays), "sum": float(np.sum(numeric)) if numeric else 0.0}


def run(store: Path) -> dict[str, dict[str, Any]]:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    out = {}
    store.mkdir(parents=True, exist_ok=True)
    for name, fn in cases():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arrays = list(_arrays(fn()))
        out[name] = _summary(arrays)
        np.savez(store / (name.replace("/", "__") + ".npz"), **{f"{i:04d}{n}": a for i, (n, a) in enumerate(arrays)})
        print(f"{name:28s} {out[name]['sha256'][:16]} {len(arrays):4d} arrays", flush=True)
    return out


def _largest_change(old: Path, new: Path) -> str:
    a, b = np.load(old), np.load(new)
    if sorted(a.files) != sorted(b.files):
        return f"arrays differ: {sorted(set(a.files) ^ set(b.files))[:4]}"
    worst, where = 0.0, ""
    for k in a.files:
        x, y = a[k], b[k]
        if x.shape != y.shape or x.dtype != y.dtype:
            return f"{k}: {x.dtype}{x.shape} -> {y.dtype}{y.shape}"
        if x.dtype.kind in "fiub" and x.size:
            x64, y64 = x.astype(np.float64), y.astype(np.float64)
            d = float(np.nanmax(np.abs(x64 - y64) / np.maximum(np.abs(x64), 1e-12)))
            if d > worst:
                worst, where = d, k
        elif not np.array_equal(x, y):
            return f"{k}: {x} -> {y}"
    return f"largest relative change {worst:.3g} in {where}"


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("record", "check"):
        print(__doc__)
        return 2
    path = Path(argv[1])
    if argv[0] == "record":
        result = run(STORE / "record")
        path.write_text(json.dumps(result, indent=1) + "\n")
        print(f"{len(result)} cases recorded in {path}")
        return 0
    reference = json.loads(path.read_text())
    result = run(STORE / "check")
    moved = [k for k in reference if result.get(k, {}).get("sha256") != reference[k]["sha256"]]
    missing = sorted(set(reference) ^ set(result))
    for k in moved:
        old = STORE / "record" / (k.replace("/", "__") + ".npz")
        new = STORE / "check" / (k.replace("/", "__") + ".npz")
        why = _largest_change(old, new) if old.exists() and new.exists() else "no recorded arrays to compare"
        print(f"MOVED {k}: {why}")
    print(f"{len(reference) - len(moved)} of {len(reference)} cases bitwise identical; "
          f"{len(moved)} moved; cases only on one side: {missing or 'none'}")
    return 1 if moved or missing else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
