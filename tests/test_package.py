"""The package as users install it: one import name, a core that imports nothing above it, no cycles.

The wheel test builds patchwrap, installs it into a folder outside the checkout and runs it there; the
static checks read every module of the repository with ``ast``.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"patchwrap": "patchwrap", "adapters": "patchwrap.adapters", "evals": "patchwrap.evals",
           "finetune": "patchwrap.finetune"}
ABOVE_CORE = ("patchwrap.adapters", "patchwrap.evals", "patchwrap.finetune")
BARE = re.compile(r"^(adapters|evals|finetune)(\.|$)")


def project_modules() -> dict[str, Path]:
    """Installed module name -> source file, for every module of the four package folders."""
    out = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).glob("*.py")):
            out[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return out


def imports_of(module: str, path: Path, *, top_level_only: bool) -> list[tuple[str, int]]:
    """(absolute module imported, line) for each import statement; relative ones are resolved."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.stem == "__init__" else module.rpartition(".")[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((name, node.lineno))
            found += [(f"{name}.{alias.name}", node.lineno) for alias in node.names]
    return found


def test_no_module_imports_the_bare_folder_names():
    """``adapters``, ``evals`` and ``finetune`` are never top-level names: only ``patchwrap.*``."""
    files = [*ROOT.glob("*.py"), *(p for f in [*FOLDERS, "tests"] for p in (ROOT / f).rglob("*.py"))]
    bad = [f"{p.relative_to(ROOT)}:{line} imports {name}" for p in files
           for name, line in imports_of("tests.x" if p.parent.name == "tests" else "x", p, top_level_only=False)
           if BARE.match(name)]
    assert not bad, bad


def test_configs_and_readme_name_only_patchwrap_modules():
    """``module:factory`` strings and ``python -m`` commands in configs, the README and docs/ use the installed names."""
    spec = re.compile(r"(?<![\w./-])(adapters|evals|finetune)\.[A-Za-z_][\w.]*(:|\s|`|$)")
    texts = [ROOT / "README.md", *sorted(ROOT.glob("docs/*.md")), *ROOT.glob("*/configs/*.yaml")]
    bad = [f"{p.relative_to(ROOT)}: {m.group(0)!r}" for p in texts for m in spec.finditer(p.read_text())]
    assert not bad, bad


def _installed_layout(into: Path) -> Path:
    """The four package folders copied as they install (adapters/ as patchwrap/adapters/, ...), sources only."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "demo_model", "configs")
    shutil.copytree(ROOT / "patchwrap", into / "patchwrap", ignore=ignore)
    for folder, package in FOLDERS.items():
        if folder != "patchwrap":
            shutil.copytree(ROOT / folder, into / Path(*package.split(".")), ignore=ignore)
    return into


def test_the_layers_hold(tmp_path):
    """import-linter's contracts of pyproject.toml (``[tool.importlinter]``): the core's layers in pipeline order
    with the plugin layers above them, no cycles in any package (lazy imports count), ``import patchwrap``
    without torch."""
    site = _installed_layout(tmp_path / "site")
    out = subprocess.run([str(Path(sys.executable).with_name("lint-imports")), str(ROOT / "pyproject.toml")],
                         capture_output=True, text=True, cwd=site, env={**os.environ, "PYTHONPATH": str(site)})
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "3 kept, 0 broken" in out.stdout, out.stdout[-2000:]


def test_importing_and_running_the_core_loads_nothing_above_it():
    code = ("import sys, numpy as np, torch, patchwrap, patchwrap.cli, patchwrap.model.registry\n"
            "from patchwrap import PatchWrapper\n"
            "w = PatchWrapper(lambda x: torch.ones(x.shape[0], *x.shape[-2:]), patch_size=(32, 48))\n"
            "w.predict(np.zeros((64, 192, 3), np.uint8), np.array([[100., 0, 95.5], [0, 100., 31.5], [0, 0, 1]]))\n"
            "print(sorted(m for m in sys.modules if m.startswith(('patchwrap.adapters', 'patchwrap.evals', "
            "'patchwrap.finetune'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout


def test_family_adapters_never_resize_or_rescale_depth():
    """Resizing, padding and depth conversion belong to the core (``patchwrap.model.model_input``): no adapter
    class calls ``interpolate``/``pad`` or multiplies by a focal itself."""
    bad = []
    for path in (ROOT / "adapters").glob("*.py"):
        tree = ast.parse(path.read_text())
        for cls in (n for n in tree.body if isinstance(n, ast.ClassDef)):
            if not any(getattr(b, "id", getattr(b, "attr", "")) == "DepthAdapter" for b in cls.bases):
                continue
            for node in ast.walk(cls):
                if isinstance(node, ast.Call):
                    name = getattr(node.func, "attr", getattr(node.func, "id", ""))
                    if name in ("interpolate", "pad", "resize"):
                        bad.append(f"{path.name}:{node.lineno} {cls.name} calls {name}")
                if isinstance(node, ast.Attribute) and node.attr == "canonical_focal" and isinstance(node.ctx, ast.Load):
                    parent_ok = cls.name == "Metric3DAdapter"  # it checks the constraints keep one
                    if not parent_ok:
                        bad.append(f"{path.name}:{node.lineno} {cls.name} reads canonical_focal")
    assert not bad, bad


def _site_packages() -> str:
    return sysconfig.get_paths()["purelib"]


def test_a_source_checkout_resolves_the_builtin_adapters_without_install_metadata(tmp_path):
    """``python -S`` with only the checkout and the dependencies on the path: no .pth (so no editable
    finder) and no entry point of patchwrap; the registry still finds every built-in adapter."""
    code = ("import importlib.metadata as md, patchwrap, patchwrap.adapters, patchwrap.evals.demo\n"
            "from patchwrap.model.registry import BUILTIN_ADAPTERS, get_adapter\n"
            "assert not list(md.entry_points(group='patchwrap.adapters')), 'an entry point is visible'\n"
            "print(patchwrap.adapters.__file__)\n"
            "print(' '.join(get_adapter(n).__name__ for n in sorted(BUILTIN_ADAPTERS)))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), _site_packages()])}
    out = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    where, names = out.stdout.strip().splitlines()
    assert Path(where) == ROOT / "adapters" / "__init__.py"
    assert names.split() == ["BaselineAdapter", "CallableAdapter", "DepthAnythingV2Adapter", "DPTAdapter",
                             "HFDepthAdapter", "Metric3DAdapter", "NeWCRFsAdapter", "UniDepthAdapter"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--disable-pip-version-check", "-w", str(out), str(ROOT)], check=True, capture_output=True)
    (path,) = out.glob("patchwrap-*.whl")
    return path


def test_the_wheel_installs_one_top_level_name(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"patchwrap", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    for needed in ("patchwrap/adapters/metric3d.py", "patchwrap/evals/demo_model/street_warp_resnet10t.safetensors",
                   "patchwrap/evals/demo_model/RECIPE.md", "patchwrap/finetune/configs/baseline_kitti_warp.yaml",
                   "patchwrap/evals/configs/world_wide_warp.yaml", "patchwrap/py.typed"):
        assert needed in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") or n.endswith(".dist-info/LICENSE") for n in names)


def test_the_installed_wheel_imports_and_runs_the_demo_outside_the_checkout(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--disable-pip-version-check",
                    "--target", str(site), str(wheel)], check=True, capture_output=True)
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import patchwrap, patchwrap.adapters, patchwrap.adapters.metric3d, patchwrap.finetune\n"
            "print(patchwrap.__file__); print(patchwrap.adapters.__file__)\n"
            "try:\n    import adapters\nexcept ImportError:\n    print('no adapters')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=work, check=True)
    first, second, third = out.stdout.strip().splitlines()
    assert Path(first).is_relative_to(site) and Path(second).is_relative_to(site)
    assert third == "no adapters"
    demo = subprocess.run([sys.executable, "-m", "patchwrap", "demo", "--out", str(work / "demo")],
                          capture_output=True, text=True, env=env, cwd=work)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert (work / "demo" / "report.md").is_file() and list((work / "demo").glob("figure_000_*.png"))


def test_tests_share_stand_ins_through_a_helper_module_not_each_other():
    bad = [f"{p.name}:{line} imports {name}" for p in (ROOT / "tests").glob("test_*.py")
           for name, line in imports_of("tests.x", p, top_level_only=False)
           if name.split(".")[0].startswith("test_") or name.startswith("tests.test_")]
    specs = [f"{p.name}: {m.group(0)}" for p in (ROOT / "tests").glob("test_*.py")
             for m in re.finditer(r"[\"'](test_\w+):", p.read_text()) if m.group(1) != p.stem]
    assert not bad and not specs, bad + specs
