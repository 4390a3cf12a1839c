"""``patchwrap demo``: the bundled street-world model on a held-out world frame, through ``patchwrap.evals.demo``
(imported when the command runs: the core never imports it)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["demo_command"]


def demo_command(args: argparse.Namespace) -> int:
    """Run the demo on the frame and camera asked for, print its report and what it wrote."""
    from patchwrap.evals.demo import run_demo

    options = {} if args.camera == "pinhole" else {"camera": args.camera}  # run_demo's own default is the pinhole
    if args.out is None:
        args.out = Path("outputs/demo" if args.camera == "pinhole" else f"outputs/demo_{args.camera}")
    summary = run_demo(args.out, seed_index=args.frame, **options)
    print(summary["report"])
    print(f"frame {summary['frame']} in {summary['seconds']:.1f} s; wrote {args.out}/report.md, summary.json, "
          f"per_image.csv, figure_000_{summary['frame']}.png")
    return 0
