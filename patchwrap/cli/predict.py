"""``patchwrap predict``: depth of images, folders, a manifest's images or the demo scene, patch by patch.

``run_predict`` checks every input and its camera (``camera_options``, ``images``) before the model is built
(``factory``), then reads and predicts one image at a time, writing ``<image>_depth.png`` (uint16, metres x
256), ``<image>_depth.npy``, ``<image>_color.png`` (the layout drawn) and ``summary.json`` with each image's
camera and depth kind.
"""

from __future__ import annotations

import argparse
import fnmatch
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from tqdm import tqdm

from ..cameras import Camera, Pinhole
from ..data.io import write_depth_png, write_image, write_json, write_npy
from ..data.manifest import ManifestEntry
from ..validation import check_intrinsics_fit
from ..wrapper import PatchWrapper
from .camera_options import (
    GIVE_CAMERA,
    command_camera,
    entry_camera,
    json_calibration,
    load_manifest,
    read_camera_arg,
    single_K,
)
from .common import DEMO_HFOV_DEG, DEMO_SIZE, MissingInputError, UsageError, plural, singular_counts
from .factory import build_wrapper
from .images import image_files, output_stems, read_image, sidecar

__all__ = ["predict_command", "run_predict", "DEPTH_KIND_WORDS"]

DEPTH_KIND_WORDS = {"z": "z-depth", "distance": "distance along each ray"}

#: (output name, what the model gets, uint8 RGB, exact depth or None, camera, where the camera comes from, path)
_Job = tuple[str, Any, np.ndarray, Optional[np.ndarray], Any, str, Any]


def predict_command(args: argparse.Namespace) -> int:
    """``patchwrap predict``: predict, then print a line per image and what was written."""
    summary = run_predict(args)
    for entry in summary["images"]:
        print(singular_counts(f"{entry['image']}: {entry['layout']}; {DEPTH_KIND_WORDS[entry['depth_kind']]}, "
                              f"valid {100 * entry['valid_fraction']:.1f}%, predict {entry['predict_seconds']:.2f} s"))
        if entry["clipped_above_255.99m"]:
            print(f"  {plural(entry['clipped_above_255.99m'], 'pixel')} above 255.99 m clipped in the 16-bit PNG")
        if "abs_rel_vs_exact_depth" in entry:
            e = entry["abs_rel_vs_exact_depth"]
            print(f"  relative error vs the scene's exact depth: median {e['median']:.2e}, p99 {e['p99']:.2e}")
    kind = summary["depth_kind"]
    what = DEPTH_KIND_WORDS[kind] if kind else "each image's depth kind in summary.json"
    print(f"{plural(len(summary['images']), 'image')}; wrote {args.out}/: <image>_depth.png (uint16, metres x 256; "
          f"{what}), <image>_depth.npy, <image>_color.png (layout drawn), summary.json (with each image's camera and "
          "depth kind)")
    return 0


def run_predict(args: argparse.Namespace) -> dict:
    """Predict every image the arguments name (or the demo scene) and write its outputs; returns the summary."""
    if args.demo == bool(args.images or args.manifest is not None):
        raise UsageError("give image files or folders (or --manifest), or --demo (not both)")
    if args.demo:
        wrapper, jobs, total = _demo_jobs(args)
    else:
        inputs = _predict_inputs(args)
        wrapper = build_wrapper(args)
        jobs, total = _read_jobs(inputs), len(inputs)
    results = [_predict_one(wrapper, job, args.out)
               for job in tqdm(jobs, total=total, desc="predict", unit="image", disable=total < 2)]
    Ks = [r["K"] for r in results]
    kinds = {r["depth_kind"] for r in results}
    # "K": the one K of the run, or None where the images had different K or are not pinhole (each entry holds its
    # own camera); "depth_kind" likewise
    summary = {"K": Ks[0] if all(k == Ks[0] for k in Ks) else None,
               "depth_kind": next(iter(kinds)) if len(kinds) == 1 else None, "adapter": args.adapter,
               "method": args.method, "images": results}
    write_json(args.out / "summary.json", summary)
    return summary


def _demo_jobs(args: argparse.Namespace) -> tuple[PatchWrapper, list[_Job], int]:
    """``--demo``: the generated scene with its exact depth, seen by the command line's camera or the demo's own;
    its image is written as demo_image.png."""
    from ..synthetic import demo_camera, render_scene

    if args.calib is not None:
        raise UsageError("--demo renders its own scene: give its camera with --K, --camera FILE or --colmap, "
                         "not --calib")
    camera, label = command_camera(args)
    wrapper = build_wrapper(args)
    if camera is None:
        camera, label = demo_camera(DEMO_SIZE, DEMO_HFOV_DEG), "demo"
    size = camera.image_size if isinstance(camera, Camera) else DEMO_SIZE
    kind = args.depth_kind or (camera.default_depth_kind if isinstance(camera, Camera) else "z")
    image_t, truth = render_scene(size, camera, depth_kind=kind)
    rgb = (image_t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    write_image(args.out / "demo_image.png", rgb)
    return wrapper, [("demo", image_t, rgb, truth.numpy(), camera, str(label), "the demo scene")], 1


def _predict_one(wrapper: PatchWrapper, job: _Job, out: Path) -> dict[str, Any]:
    """Predict one image, write its outputs; its summary.json entry."""
    stem, image, rgb, truth, camera, label, path = job
    size = (int(rgb.shape[0]), int(rgb.shape[1]))
    _check_camera_fits(camera, label, path, size)
    t0 = time.perf_counter()
    pred = wrapper.predict(image, camera)
    seconds = time.perf_counter() - t0
    depth = np.asarray(pred.depth.cpu() if torch.is_tensor(pred.depth) else pred.depth)
    valid = np.asarray(pred.valid.cpu() if torch.is_tensor(pred.valid) else pred.valid)
    clipped = _save(out, stem, rgb, depth, valid, pred.layout, pred.depth_kind)
    K, camera_dict = _camera_record(camera, size)
    entry = {"image": stem, "K": K, "camera": camera_dict, "camera_source": label, "depth_kind": pred.depth_kind,
             "layout": pred.layout.describe(), "valid_fraction": float(valid.mean()),
             "predict_seconds": round(seconds, 4), "clipped_above_255.99m": clipped,
             "patch_centers": [_finite_or_none(p.center) for p in pred.layout.patches]}
    if getattr(pred.layout, "is_ray", False):
        entry["patch_directions"] = [[float(v) for v in p.direction] for p in pred.layout.patches]
    if pred.patch_scales is not None:
        sc = pred.patch_scales
        entry["patch_scales"] = [float(v) for v in sc.scales]
        entry["overlaps"] = [{"patches": [int(i), int(j)] if j < len(sc.scales) else [int(i), "anchor"],
                              "median_abs_log_difference_before": float(b), "after": float(a)}
                             for (i, j), b, a in zip(sc.pairs, sc.before, sc.residuals)]
    if truth is not None:
        ok = valid & (truth > 0)
        rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
        entry["abs_rel_vs_exact_depth"] = {"median": float(np.median(rel)), "p99": float(np.percentile(rel, 99))}
    return entry


def _predict_inputs(args: argparse.Namespace) -> list[tuple[str, Path, Any, str]]:
    """(output name, image file, camera, where the camera comes from) of every image to predict, all checked before
    the model is built. The camera is a 3x3 K (pinhole: as given) or a ``patchwrap.cameras`` camera."""
    pattern = args.glob
    manifests: list[tuple[list[ManifestEntry], Path, str]] = []
    plain: list[Path] = []
    if args.manifest is not None:
        if args.images:
            raise UsageError("give image files or folders, or --manifest (not both)")
        manifests.append((*load_manifest(args.manifest, "--manifest"), f"--manifest {args.manifest}"))
    for item in args.images:
        if item.is_dir() and (item / "manifest.json").is_file():
            manifests.append((*load_manifest(item / "manifest.json", str(item)), str(item / "manifest.json")))
        else:
            plain.append(item)  # a missing one is reported by image_files, after the camera options are checked
    if args.calib is not None and not Path(args.calib).is_file():
        raise UsageError(f"--calib: no file {args.calib}")
    shared_camera, shared_label = command_camera(args)
    calib_entries: dict[Path, ManifestEntry] = {}
    calib_manifest: Optional[tuple[list[ManifestEntry], Path]] = None
    if args.calib is not None and Path(args.calib).suffix.lower() == ".json":
        found = json_calibration(Path(args.calib))
        if isinstance(found, tuple):
            calib_manifest = (list(found[0]), found[1])
            calib_entries = {(found[1] / e.image).resolve(): e for e in found[0]}
        else:
            shared_camera, shared_label = found, f"--calib {args.calib}"
    if plain and shared_camera is None and calib_manifest is None \
            and any(not p.exists() and sidecar(p) is None for p in plain):
        raise UsageError(GIVE_CAMERA)

    def given(path: Path) -> tuple[Any, Optional[str]]:
        """The camera the command line gives an image: one for all, or its --calib manifest entry's."""
        if shared_camera is not None:
            return shared_camera, shared_label
        if path.resolve() in calib_entries:
            assert calib_manifest is not None
            where = f"--calib {args.calib}"
            return entry_camera(calib_entries[path.resolve()], calib_manifest[1], where), where
        return None, None

    jobs: list[tuple[Path, Any, str]] = []
    for entries, root, where in manifests:
        chosen = [e for e in entries if pattern is None or fnmatch.fnmatch(e.image, pattern)]
        for e in chosen:
            path = root / e.image
            if not path.is_file():
                raise MissingInputError(f"{where}: no image {path}")
            camera, label = given(path)
            if camera is None:
                camera, label = entry_camera(e, root, where), where
            jobs.append((path, camera, label))
    if plain:
        files = image_files(plain, pattern)
        fallback: Optional[np.ndarray] = None
        uncamera: list[Path] = []
        for f in files:
            beside = sidecar(f)
            if beside is not None:  # the image's own camera wins over the command line's
                jobs.append((f, read_camera_arg(beside, f"camera file beside {f}"), str(beside)))
                continue
            camera, label = given(f)
            if camera is None and calib_manifest is not None:
                if fallback is None:
                    fallback = single_K(calib_manifest[0], Path(args.calib), f"to {f}, which it does not list")
                camera, label = fallback, f"--calib {args.calib}"
            if camera is None:
                uncamera.append(f)
                continue
            jobs.append((f, camera, str(label)))
        if uncamera:
            names = ", ".join(str(f) for f in uncamera[:4]) + (", ..." if len(uncamera) > 4 else "")
            raise UsageError(f"{GIVE_CAMERA}; no camera for {plural(len(uncamera), 'image')}: {names}")
    if not jobs:
        raise MissingInputError("no images to predict" + (f" matching --glob {pattern!r}" if pattern else ""))
    stems = output_stems([p for p, _, _ in jobs])
    return [(stem, path, camera, label) for stem, (path, camera, label) in zip(stems, jobs)]


def _check_camera_fits(camera: Any, label: str, path: Any, size: tuple[int, int]) -> None:
    """A camera of another image size is the user's mistake: a UsageError naming the image and both sizes."""
    if isinstance(camera, Camera):
        if camera.image_size != size:
            raise UsageError(f"{label}: the camera is for images of {camera.width} x {camera.height} (W x H), but "
                             f"{path} is {size[1]} x {size[0]}; give the camera of this image (a resized image needs "
                             "camera.scaled)")
        return
    try:  # a K given on the command line (or in a manifest) for an image of another size
        check_intrinsics_fit(np.asarray(camera, dtype=np.float64), size)
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None


def _camera_record(camera: Any, size: tuple[int, int]) -> tuple[Optional[list], dict[str, Any]]:
    """(K as a list where the camera is pinhole, else None; the camera dict, as camera_from_dict reads it)."""
    if not isinstance(camera, Camera):
        K = np.asarray(camera, dtype=float)
        return K.tolist(), Pinhole.from_matrix(K, size).to_dict()
    return (camera.pinhole_K().tolist() if camera.is_pinhole else None), camera.to_dict()


def _finite_or_none(values: Iterable[float]) -> list[Optional[float]]:
    """Numbers for JSON: a non-finite one (the centre of a patch looking sideways) becomes None."""
    return [float(v) if math.isfinite(float(v)) else None for v in values]


def _save(out: Path, stem: str, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout: Any,
          depth_kind: str = "z") -> int:
    """<stem>_depth.npy, <stem>_depth.png (uint16, metres x 256) and <stem>_color.png (the layout drawn); returns
    how many pixels the PNG clipped."""
    write_npy(out / f"{stem}_depth.npy", depth.astype(np.float32))
    clipped = write_depth_png(out / f"{stem}_depth.png", depth)
    from patchwrap.evals.figures import predict_figure  # above the core: imported when a figure is drawn

    what = "predicted distance along each ray" if depth_kind == "distance" else "predicted depth"
    write_image(out / f"{stem}_color.png", predict_figure(rgb, depth, valid, layout, title=f"{stem}: {what}",
                                                         depth_kind=depth_kind))
    return clipped


def _read_jobs(files: Sequence[tuple[str, Path, Any, str]]) -> Iterator[_Job]:
    """One image at a time, read when its turn comes: a folder is never held in memory whole."""
    for stem, f, camera, label in files:
        image, rgb = read_image(f)
        yield stem, image, rgb, None, camera, label, f
