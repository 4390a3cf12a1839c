"""patchwrap.evals.evaluate through a fisheye (issue 12): warp, full and undistort on a tiny fisheye manifest
written as PNGs, compared like with like, each on its own pixels and on the common ones, by off-axis angle.

Two models, both exact readers of the rendered scene:

* ``DistanceOracle`` reads the distance from the red channel and returns the z' its camera K' implies. It is
  blind to distortion (every method converts its output back along the rays it believed), so every method
  scores near-perfectly where it predicts: what this checks is the evaluation's geometry (kinds, pixels).
* ``ApparentSizeOracle`` reads the distance the same way but its metric scale from the apparent size of a
  texture of known angular frequency, measured in pixels and turned into radians through its K': how a
  pinhole model perceives scale. A warp patch is a true pinhole view, so it is exact there; the raw fisheye
  fed as a pinhole (``full``) stretches the texture off axis, so its error grows with the off-axis angle.
"""

from __future__ import annotations

import json
import math
import warnings

import cv2
import numpy as np
import pytest
import torch

from patchwrap import PatchWrapper
from patchwrap.cameras import Fisheye
from patchwrap.evals.datasets import ManifestDataset
from patchwrap.evals.evaluate import evaluate
from patchwrap.synthetic import DISTANCE_SCALE, DistanceOracle, render_scene

#: a 190-degree Kannala-Brandt fisheye at 128x128 (the 1024x1024 fisheye of test_any_camera scaled by 1/8)
CAMERA = Fisheye(fx=37.5, fy=37.5, cx=63.5, cy=63.5, k1=0.02, k2=-0.003, width=128, height=128,
                 max_angle=math.radians(95.0))
#: warp patches of a fixed size: planning stays around a second
WARP_PATCH = (48, 72)
RINGS_K = 16.0  # phase per radian of the ring texture ApparentSizeOracle reads its scale from
#: the rings' axis: 83 degrees off axis straight down, under the ego-car mask (its other pole, 97 degrees up, is
#: beyond the 95-degree image circle), so the view holds no pole of the rings, where their phase has no gradient
RINGS_AXIS = np.array([0.0, math.sin(math.radians(83.0)), math.cos(math.radians(83.0))])
EGO_CAR = (slice(110, None), slice(40, 88))  # rows, columns of the mask's ego car


def ring_scene(camera):
    """render_scene's image (distance in red; black where the camera does not see) with rings of angular
    frequency RINGS_K about RINGS_AXIS in green (cos) and blue (sin), and the true distance."""
    image, dist = render_scene(camera.image_size, camera, "distance")
    rays, _ = camera.pixel_rays()
    phase = RINGS_K * torch.arccos((rays @ torch.as_tensor(RINGS_AXIS)).clamp(-1, 1))
    seen = dist > 0
    green = torch.where(seen, 0.5 + 0.45 * torch.cos(phase), 0.0).float()
    blue = torch.where(seen, 0.5 + 0.45 * torch.sin(phase), 0.0).float()
    return torch.stack([image[0], green, blue]), dist


class ApparentSizeOracle(torch.nn.Module):
    """Distance from the red channel, rescaled by the angular frequency of the rings as its camera K' makes them
    out, over RINGS_K: the phase gradient g per pixel, measured in radians of the sphere through the metric K'
    implies (k' = sqrt(g^T G^-1 g), G the pull-back of the unit sphere's metric by the pixel rays of K'). Exact
    on a true pinhole view; 0 (masked by the wrapper) where the texture is cut (image border, outside the view)."""

    step = 2  # central differences over +-2 pixels

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        n, _, h, w = images.shape
        x, s = images.double(), self.step
        phi = torch.atan2(x[:, 2] - 0.5, x[:, 1] - 0.5)

        def wrap(a):
            return torch.remainder(a + math.pi, 2 * math.pi) - math.pi

        gx, gy = torch.zeros_like(phi), torch.zeros_like(phi)
        gx[:, :, s:-s] = wrap(phi[:, :, 2 * s:] - phi[:, :, :-2 * s]) / (2 * s)
        gy[:, s:-s, :] = wrap(phi[:, 2 * s:, :] - phi[:, :-2 * s, :]) / (2 * s)
        g = torch.hypot(gx, gy)
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                              indexing="ij")
        u, v = u.expand(n, h, w), v.expand(n, h, w)
        Kinv = torch.linalg.inv(K.double())

        def ray(uu, vv):
            r = torch.einsum("bij,bhwj->bhwi", Kinv, torch.stack([uu, vv, torch.ones_like(uu)], -1))
            return r / r.norm(dim=-1, keepdim=True)

        dx, dy = ray(u + 0.5, v) - ray(u - 0.5, v), ray(u, v + 0.5) - ray(u, v - 0.5)
        gxx, gxy, gyy = (dx * dx).sum(-1), (dx * dy).sum(-1), (dy * dy).sum(-1)
        believed = torch.sqrt((gyy * gx ** 2 - 2 * gxy * gx * gy + gxx * gy ** 2).clamp_min(0) / (gxx * gyy - gxy ** 2))
        distance = x[:, 0] * DISTANCE_SCALE * believed / RINGS_K
        amplitude = torch.hypot(x[:, 1] - 0.5, x[:, 2] - 0.5)
        ok = -torch.nn.functional.max_pool2d(-amplitude[:, None], 2 * s + 1, 1, s)[:, 0] > 0.3
        ok[:, :s] = ok[:, -s:] = False
        ok[:, :, :s] = ok[:, :, -s:] = False
        ray_norm = torch.einsum("bij,bhwj->bhwi", Kinv, torch.stack([u, v, torch.ones_like(u)], -1)).norm(dim=-1)
        return torch.where(ok & (g > 1e-3), distance / ray_norm, 0.0).float()


def write_fisheye_manifest(folder, image, depth, depth_kind, mask=None):
    """One frame as a manifest folder: a.png (RGB), a_depth.png (uint16, metres x 256), mask.png, manifest.json."""
    folder.mkdir(parents=True, exist_ok=True)
    rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    assert cv2.imwrite(str(folder / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert cv2.imwrite(str(folder / "a_depth.png"), np.round(np.asarray(depth) * 256).astype(np.uint16))
    entry = {"image": "a.png", "depth": "a_depth.png", "depth_scale": 256.0, "depth_kind": depth_kind,
             "camera": CAMERA.to_dict()}
    if mask is not None:
        assert cv2.imwrite(str(folder / "mask.png"), np.where(mask, 255, 0).astype(np.uint8))
        entry["valid_mask"] = "mask.png"
    (folder / "manifest.json").write_text(json.dumps([entry]))
    return folder


def wrappers(model):
    return {"warp": PatchWrapper(model, method="warp", patch_size=WARP_PATCH, invalid_depth="mask"),
            "full": PatchWrapper(model, method="full", invalid_depth="mask"),
            "undistort": PatchWrapper(model, method="undistort", invalid_depth="mask")}


def run(wrapped, data, out, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the oracles' 0 outside the view, masked on purpose
        return evaluate(wrapped, ManifestDataset(data), out, progress=False, **kw)


def test_distance_predictions_are_scored_against_z_ground_truth_like_with_like(tmp_path):
    image, z = render_scene(CAMERA.image_size, CAMERA, "z")  # z: 0 at and past 90 degrees
    data = write_fisheye_manifest(tmp_path / "data", image, z.numpy(), "z")
    summary = run(wrappers(DistanceOracle()), data, tmp_path / "out", figures=0)
    row = json.loads((tmp_path / "out" / "per_image.jsonl").read_text())
    assert row["camera"] == "opencv_fisheye" and row["depth_kind"] == "z"
    for m in ("warp", "full", "undistort"):  # each predicts distance (the fisheye's kind), scored as z
        for pixels in ("common", "own"):
            a = summary[pixels][m]["all"]
            assert a["abs_rel"] < 0.01 and a["d1"] > 0.999, (m, pixels, a)
    cov = summary["coverage"]
    truth = row["pixels"]["ground_truth"]
    assert truth == int(((z.numpy() * 256).round() / 256 > 1e-3).sum())
    assert cov["warp"]["share_of_ground_truth"] > 0.97 and cov["full"]["share_of_ground_truth"] > 0.99
    assert cov["undistort"]["share_of_ground_truth"] < 0.7  # one 120-degree view of a 190-degree lens
    common = summary["common"]["warp"]["all"]["pixels"]
    assert common == summary["own"]["undistort"]["all"]["pixels"] == summary["common"]["full"]["all"]["pixels"]
    # z is undefined past 90 degrees: nothing is scored there, the angle table says so with "-"
    assert summary["own"]["warp"]["90-100 deg"]["pixels"] == 0
    report = summary["report"]
    assert "| method, common pixels | 0-30 deg | 30-60 deg | 60-90 deg | 90-100 deg |" in report
    assert "left | centre | right" not in report  # thirds are for pinhole images
    assert "| share of ground truth | predicted |" in report
    own = report.split("Each method on its own valid pixels")[1]
    line = next(ln for ln in own.splitlines() if ln.startswith("| undistort |"))
    assert line.endswith(f"| {summary['own']['undistort']['all']['pixels']} | "
                         f"{100 * cov['undistort']['share_of_ground_truth']:.1f}% | "
                         f"{100 * cov['undistort']['predicted_share_of_image']:.1f}% |")
    assert "ground truth: z (z = z-depth)" in report


def test_warp_scores_near_perfectly_through_a_fisheye_where_full_does_not(tmp_path):
    mask = np.ones(CAMERA.image_size, bool)
    mask[EGO_CAR] = False  # an ego car: its ground truth is never scored
    image, dist = ring_scene(CAMERA.with_mask(mask))
    dist = dist.numpy()
    dist[EGO_CAR] = 12.0  # what a LiDAR sees of the ego car: the mask PNG keeps it out of the scores
    data = write_fisheye_manifest(tmp_path / "data", image, dist, "distance", mask)
    summary = run(wrappers(ApparentSizeOracle()), data, tmp_path / "out", figures=1)
    common, own, cov = summary["common"], summary["own"], summary["coverage"]
    assert common["warp"]["all"]["abs_rel"] < 0.02 and common["warp"]["all"]["d1"] > 0.99
    assert common["undistort"]["all"]["abs_rel"] < 0.02  # a true pinhole view too, but of the centre only
    assert common["full"]["all"]["abs_rel"] > 0.15 and common["full"]["all"]["d1"] < 0.8
    for reg, limit in (("0-30 deg", 0.01), ("30-60 deg", 0.01), ("60-90 deg", 0.03)):
        assert own["warp"][reg]["abs_rel"] < limit, (reg, own["warp"][reg])
    full = [own["full"][reg]["abs_rel"] for reg in ("0-30 deg", "30-60 deg", "60-90 deg", "90-100 deg")]
    assert full == sorted(full) and full[-1] > 1.0  # the fisheye's compression grows off axis
    assert own["undistort"]["90-100 deg"]["pixels"] == 0 < own["warp"]["90-100 deg"]["pixels"]
    row = json.loads((tmp_path / "out" / "per_image.jsonl").read_text())
    seen = CAMERA.with_mask(mask).valid_mask()
    assert row["pixels"]["image"] == seen.sum() and row["pixels"]["ground_truth"] <= seen.sum()
    assert cov["warp"]["scored_pixels"] <= row["pixels"]["ground_truth"]
    assert cov["warp"]["share_of_ground_truth"] > 0.9 > 0.6 > cov["undistort"]["share_of_ground_truth"]
    report = summary["report"]
    assert "| method, each method on its own pixels | 0-30 deg |" in report and "ground truth: distance" in report
    assert [p.name for p in (tmp_path / "out").glob("figure_*.png")] == ["figure_000_a.png"]


def test_pinhole_items_keep_the_thirds_and_get_no_angle_table(tmp_path):
    from patchwrap.synthetic import demo_camera

    K = demo_camera((60, 180), 90.0)
    image, z = render_scene((60, 180), K)
    items = [{"image": image, "depth": z.numpy().astype(np.float32), "K": K, "name": "p"}]
    summary = evaluate({"warp": PatchWrapper(DistanceOracle(), patch_size=(48, 72))}, items, tmp_path,
                       progress=False, figures=0)
    assert set(summary["own"]["warp"]) == {"all", "left", "centre", "right"}
    assert "left | centre | right" in summary["report"] and " deg |" not in summary["report"]
    assert "Cameras:" not in summary["report"]


@pytest.mark.filterwarnings("ignore:masking .* patch pixels:RuntimeWarning")
@pytest.mark.parametrize("kind", ["z", "distance"])
def test_in_memory_items_with_a_camera_follow_its_default_depth_kind(tmp_path, kind):
    """Items without "depth_kind" hold the camera's own kind (distance for a fisheye)."""
    camera = CAMERA.scaled(0.5)
    image, depth = render_scene(camera.image_size, camera, kind)
    item = {"image": image, "depth": depth.numpy().astype(np.float32), "camera": camera, "name": "f"}
    if kind == "z":
        item["depth_kind"] = "z"
    summary = evaluate({"full": PatchWrapper(DistanceOracle(), method="full", invalid_depth="mask")}, [item],
                       tmp_path, progress=False, figures=0)
    assert summary["own"]["full"]["all"]["abs_rel"] < 1e-3 and summary["depth_kinds"] == [kind]
    fp = json.loads((tmp_path / "run.json").read_text())
    assert fp["dataset"]["cameras"][0]["model"] == "opencv_fisheye"
