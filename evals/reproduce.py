"""The seed paper's table-1/table-2 experiment on the street world: Full, Crop and Warp models of one
architecture and budget, trained on ``patchwrap.evals.world`` frames and scored on unseen seeds.

One command per step (the README lists them with the budget):

- ``python -m patchwrap.evals.reproduce data --preset kitti --out outputs/world/kitti_test`` writes a held-out split
  (seeds ``TEST_SEEDS``) as a manifest folder for ``patchwrap eval``;
- ``patchwrap finetune evals/configs/world_kitti_warp.yaml`` trains one run (``world_{preset}_{method}.yaml``);
- ``patchwrap eval ... --checkpoint full=...,crop=...,warp=...`` scores the three models, each with its method;
- ``python -m patchwrap.evals.reproduce table outputs/repro/kitti_eval [...]`` prints the tables shaped like the paper's;
- ``python -m patchwrap.evals.reproduce bundle outputs/repro/world_wide_warp/model.safetensors`` stores a run's weights in
  float16 as the bundled demo model (``evals/demo_model/``).

``small_net`` and ``world_split`` are the factories the configs and ``patchwrap eval`` name.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, Optional

from .street_net import DEMO_MODEL, SMALL_NET, small_net

__all__ = ["small_net", "world_split", "table_markdown", "main", "SMALL_NET"]


def world_split(preset: str = "kitti", split: Literal["train", "val", "test"] = "train", count: int = 100,
                cache_dir: Optional[str] = None):
    """``count`` frames of a world split as a data set (the configs' ``kind: factory``): ``train`` the first
    training seeds, ``val`` the last ones (never trained on in these runs), ``test`` the held-out seeds."""
    from .world import TEST_SEEDS, TRAIN_SEEDS, StreetWorld

    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
    seeds = {"train": TRAIN_SEEDS[:count], "val": TRAIN_SEEDS[-count:], "test": TEST_SEEDS[:count]}[split]
    return StreetWorld(preset, seeds=seeds, cache_dir=cache_dir)


def bundle(weights: Path, out: Optional[Path] = None) -> Path:
    """A trained ``small_net`` state in float16 (the focal buffer too), written atomically with its metadata."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from patchwrap.data.io import atomic_write

    out = DEMO_MODEL if out is None else Path(out)
    state = load_file(str(weights))
    with safe_open(str(weights), framework="pt") as f:
        metadata = dict(f.metadata() or {})
    small_net().load_state_dict(state, strict=True)  # refuses weights of another architecture
    half = {k: (v.half() if v.is_floating_point() and k != "focal" else v).contiguous() for k, v in state.items()}
    metadata["patchwrap.source"] = str(weights)
    atomic_write(out, lambda tmp: save_file(half, tmp, metadata=metadata))
    return out


_TABLE_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "d1", "d2", "d3")


def table_markdown(summaries: Sequence[tuple[str, dict]]) -> str:
    """Table 1 (common pixels, whole image) and table 2 (AbsRel and d1 by image third) for each preset."""
    lines = ["| preset | method | " + " | ".join(_TABLE_KEYS) + " | pixels |",
             "|---|---|" + "---|" * (len(_TABLE_KEYS) + 1)]
    for preset, s in summaries:
        for method, regions in s["common"].items():
            r = regions["all"]
            lines.append(f"| {preset} | {method} | " + " | ".join(f"{r[k]:.4f}" for k in _TABLE_KEYS)
                         + f" | {r['pixels']} |")
    lines += ["", "| preset | method | left AbsRel / d1 | centre AbsRel / d1 | right AbsRel / d1 |", "|---|---|---|---|---|"]
    for preset, s in summaries:
        for method, regions in s["common"].items():
            cells = [f"{regions[k]['abs_rel']:.4f} / {regions[k]['d1']:.4f}" for k in ("left", "centre", "right")]
            lines.append(f"| {preset} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m patchwrap.evals.reproduce", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("data", help="write a held-out world split as a manifest folder")
    d.add_argument("--preset", default="kitti")
    d.add_argument("--count", type=int, default=10)
    d.add_argument("--out", type=Path, required=True)
    b = sub.add_parser("bundle", help="store a run's weights in float16 as the bundled demo model")
    b.add_argument("weights", type=Path)
    b.add_argument("--out", type=Path, default=None, help="default: evals/demo_model/street_warp_resnet10t.safetensors")
    t = sub.add_parser("table", help="tables from patchwrap eval folders (summary.json)")
    t.add_argument("evals", nargs="+", type=Path, help="eval output folders, named <preset>_eval")
    args = parser.parse_args(argv)
    if args.command == "data":
        from .world import TEST_SEEDS, write_manifest

        path = write_manifest(args.out, args.preset, TEST_SEEDS[: args.count])
        print(f"wrote {args.count} held-out {args.preset} frames: {path}")
        return 0
    if args.command == "bundle":
        path = bundle(args.weights, args.out)
        print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB)")
        return 0
    summaries = []
    for folder in args.evals:
        summary = json.loads((folder / "summary.json").read_text())
        summaries.append((folder.name.removesuffix("_eval"), summary))
    print(table_markdown(summaries))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
