"""The ``patchwrap`` command.

``patchwrap predict IMAGE... --model module:factory [--adapter NAME] (--K ... | --calib FILE | --camera FILE |
--colmap cameras.txt:ID | --manifest FILE)`` runs a depth model patch by patch on images, folders of images or the
images of a data manifest (one camera per image); ``patchwrap predict --demo`` on a generated scene with exact depth;
``patchwrap eval DATA`` compares full / crop / warp / undistort on a data set; ``patchwrap demo [--camera fisheye]``
runs the bundled street-world model; ``patchwrap finetune CONFIG.yaml [--resume]`` fine-tunes a model on warped
patches; ``patchwrap adapters`` lists the registered adapters.

Which images and which camera (``predict``): ``--manifest FILE`` (or a folder given as input that holds a
``manifest.json``) predicts exactly the manifest's images, each with its own camera (``K``, or a ``camera`` block of
any model with its ``valid_mask``: the entry's ``source_camera``). Otherwise a folder's images are its picture files
(single-channel 16-bit PNGs, depth maps, are skipped with a notice; ``--glob`` chooses files), and the camera is one
of ``--K`` (one pinhole K for every image), ``--calib`` (a KITTI file, camera ``--camera NN``, or a JSON manifest
looked up per image), ``--camera FILE`` (``patchwrap.cameras.files.read_camera_file``: a patchwrap camera dict in
JSON/YAML, an OpenCV/ROS calibration, a KITTI-360 ``image_0x.yaml`` or a COLMAP ``cameras.txt`` with one camera) or
``--colmap cameras.txt:ID``; these four are exclusive. A camera file beside an image, ``<stem>.camera.json`` or
``<stem>.camera.yaml`` / ``.yml`` (any form ``--camera`` reads), is that image's camera and overrides the one of the
command line. The command line's camera wins over a manifest's. A camera read from a file must have its image's size.
``summary.json`` records the camera and the depth kind (``z`` or ``distance`` along the ray) of each image.

Errors in the command's own arguments (``UsageError``: a bad ``--K``, ``--calib``, ``--camera``, ``--colmap``,
camera file or manifest, a camera of another image size, a missing or unreadable image, a ``--model`` that does not
import, bad ``--methods`` / ``--checkpoint`` / ``--constraints``, an ``--out`` holding another evaluation, a
fine-tuning config error) print ``patchwrap: error: ...`` on one line and exit with status 2; any other exception
(a model's own error, a library bug) propagates with its traceback.

The package holds the parser (``parser``, torch-free: ``patchwrap --help`` imports neither torch nor numpy) and
one module per command (``predict``, ``evaluate``, ``demo``, ``finetune``, ``adapters``), imported when its
command runs; ``common`` holds the errors and the parsers of option values, ``images`` and ``camera_options``
what ``predict`` reads, ``factory`` the model and wrapper of ``predict`` and ``eval``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Optional

from .common import UsageError
from .parser import build_parser, join_negative_values

__all__ = ["main"]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command; returns its exit status: 0, or 2 for an argument the command cannot use (argparse's
    own errors and ``UsageError``, reported on stderr). Every other exception propagates."""
    parser = build_parser()
    try:
        args = parser.parse_args(join_negative_values(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:  # argparse reported a bad argument (status 2) or printed --help (0)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        return _command(args.command)(args)
    except UsageError as exc:
        print(f"patchwrap: error: {exc}", file=sys.stderr)
        return 2


def _command(name: str) -> Callable[[argparse.Namespace], int]:
    """The function that runs a command, from its module, imported only now (the parser needs none of them)."""
    if name == "predict":
        from .predict import predict_command as run
    elif name == "eval":
        from .evaluate import eval_command as run
    elif name == "demo":
        from .demo import demo_command as run
    elif name == "finetune":
        from .finetune import finetune_command as run
    else:  # "adapters", the one command left (argparse accepts no other)
        from .adapters import adapters_command as run
    return run
