#!/usr/bin/env python3
"""Quick start: ``python3 quickstart.py demo`` runs the main job, ``python3 quickstart.py test`` the tests.

On first use it makes a local ``.venv`` and installs patchwrap with its dev tools, pinned by
``constraints-ci.txt``; later runs reuse it (it reinstalls when pyproject.toml or the pins change).
``demo`` is ``patchwrap demo`` (the bundled street-world model, full vs crop vs warp); ``predict ARGS``
runs ``patchwrap predict ARGS``; extra arguments go to the command or to pytest.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".patchwrap-install"


def _fingerprint() -> str:
    h = hashlib.sha256()
    for name in ("pyproject.toml", "constraints-ci.txt"):
        h.update((ROOT / name).read_bytes())
    return h.hexdigest()


def ensure_env() -> None:
    if STAMP.exists() and STAMP.read_text() == _fingerprint():
        return
    if not (BIN / "python").exists():
        print(f"quickstart: creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    print("quickstart: installing patchwrap and its dev tools (first run only)", flush=True)
    subprocess.run([str(BIN / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                    "-c", str(ROOT / "constraints-ci.txt"), "-e", f"{ROOT}[dev]"], check=True)
    STAMP.write_text(_fingerprint())


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("demo", "predict", "test"):
        print(__doc__.strip())
        return 2
    ensure_env()
    command, rest = argv[0], argv[1:]
    if command in ("demo", "predict"):
        return subprocess.run([str(BIN / "patchwrap"), command, *rest], cwd=ROOT).returncode
    code = subprocess.run([str(BIN / "python"), "-m", "pytest", *(rest or ["-q"])], cwd=ROOT).returncode
    if code == 5:
        print("quickstart: pytest collected no tests: failing on purpose", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
