"""Every shell command and Python example of README.md and docs/*.md runs, so the docs cannot go stale.

Python blocks run in one process per page, in order and in one namespace, from the repository root; shell blocks
(``bash``, ``sh``, ``console``) run with bash from the repository root, this environment's ``bin`` first on PATH
(``.venv/bin/`` is that ``bin``), every ``outputs/...`` path moved into a temporary folder and the configs of
``*/configs/`` read from copies there. An HTML comment just before a block (``<!-- doc-test ... -->``) says what
runs instead when the block as written takes minutes or needs what this machine lacks; docs/development.md
lists its lines. The pages' links, anchors and module names are checked too, and no docstring of the package
cites a file the repository does not hold.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from conftest import require_data

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL = ("bash", "sh", "console")
LANGUAGES = (*SHELL, "python", "yaml", "toml", "text")
KEYS = ("slow", "stand-in", "note", "replace", "setup", "config", "parse-only", "shows")
FENCE = re.compile(r"^```([\w-]*)[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)
DIRECTIVE = re.compile(r"<!--\s*doc-test\b(.*)-->\Z", re.S)
DATA = re.compile(r"\.\./shared/data/([\w.-]+)")
OUTPUTS = re.compile(r"(?<![\w./-])outputs/")
CONFIG = re.compile(r"(?<![\w./-])((?:evals|finetune)/configs/[\w.-]+\.ya?ml)")
QUICKSTART = re.compile(r"(?<![\w./-])python3 quickstart\.py")
TIMEOUT = 600

QUICKSTART_STUB = """import sys
from pathlib import Path

sys.path.insert(0, {root!r})
import quickstart

quickstart.ensure_env = lambda: None  # the install into .venv: this test runs in an environment of its own
quickstart.BIN = Path({bin!r})
sys.exit(quickstart.main(sys.argv[1:]))
"""

#: run as ``python -c DRY_PARSE module args...``: the module's argument parser parses ``args`` and the run stops there
DRY_PARSE = """import argparse, runpy, sys
parse = argparse.ArgumentParser.parse_args
def parse_args(self, *args, **kwargs):
    namespace = parse(self, *args, **kwargs)
    print("doc-test: parsed", namespace, flush=True)
    raise SystemExit(0)
argparse.ArgumentParser.parse_args = parse_args
module = sys.argv[1]
sys.argv = [module, *sys.argv[2:]]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


@dataclass
class Block:
    page: Path
    line: int
    language: str
    code: str
    directives: dict[str, list[str]] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"

    def get(self, key: str) -> list[str]:
        return self.directives.get(key, [])


def parse_directive(text: str, where: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for raw in text.strip().splitlines():
        line = raw.strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        assert sep and key.strip() in KEYS, f"{where}: doc-test line {line!r}: expected one of {', '.join(KEYS)}"
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def page_blocks(page: Path) -> list[Block]:
    text = page.read_text()
    blocks = []
    for m in FENCE.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        where = f"{page.relative_to(ROOT)}:{line}"
        assert m.group(1) in LANGUAGES, f"{where}: a fenced block needs a language of {LANGUAGES}, got {m.group(1)!r}"
        before = text[: m.start()].rstrip()
        d = DIRECTIVE.match(before[before.rfind("<!--"):]) if before.endswith("-->") else None
        blocks.append(Block(page, line, m.group(1), m.group(2), parse_directive(d.group(1), where) if d else {}))
    return blocks


BLOCKS = [b for page in PAGES for b in page_blocks(page)]
SHELL_BLOCKS = [b for b in BLOCKS if b.language in SHELL]
PYTHON_PAGES = sorted({b.page for b in BLOCKS if b.language == "python"})


def with_replacements(block: Block, tmp: Path) -> str:
    code = block.code
    for rule in block.get("replace"):
        old, sep, new = rule.partition(" => ")
        assert sep and old in code, f"{block.id}: replace {old!r}: not in the block"
        code = code.replace(old, new.replace("{tmp}", str(tmp)))
    return code


def needs_data(text: str) -> None:
    for name in sorted(set(DATA.findall(text))):
        require_data(name)


def set_key(config: dict, dotted: str, value: object, where: str) -> None:
    *parents, last = dotted.split(".")
    node = config
    for key in parents:
        assert isinstance(node.get(key), dict), f"{where}: config key {dotted!r}: no section {key!r}"
        node = node[key]
    node[last] = value


def outside_paths_absolute(node: object, folder: Path) -> object:
    """String values that lead out of the repository from the config's folder (``../../../shared/data``) become
    absolute, so the copy in the temporary folder reads the same files."""
    if isinstance(node, dict):
        return {k: outside_paths_absolute(v, folder) for k, v in node.items()}
    if isinstance(node, list):
        return [outside_paths_absolute(v, folder) for v in node]
    if isinstance(node, str) and node.startswith("../"):
        target = (folder / node).resolve()
        if not target.is_relative_to(ROOT):
            return str(target)
    return node


def copy_config(relative: str, tmp: Path, block: Block) -> Path:
    """The config at ``relative`` with the block's ``config:`` overrides, at the same relative path under ``tmp``."""
    source = ROOT / relative
    assert source.is_file(), f"{block.id}: no config {relative}"
    config = outside_paths_absolute(yaml.safe_load(source.read_text()), source.parent)
    for rule in block.get("config"):
        for item in rule.split():
            key, sep, value = item.partition("=")
            assert sep, f"{block.id}: config override {item!r} is not KEY=VALUE"
            set_key(config, key, yaml.safe_load(value), block.id)
    target = tmp / relative
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(yaml.safe_dump(config, sort_keys=False))
    return target


def shell_text(text: str, block: Block, tmp: Path) -> str:
    """A shell text as it runs here: this environment's bin, outputs and configs under ``tmp``."""
    stub = tmp / "quickstart_here.py"
    if QUICKSTART.search(text) and not stub.exists():
        stub.write_text(QUICKSTART_STUB.format(root=str(ROOT), bin=str(BIN)))
    text = text.replace(".venv/bin/", f"{BIN}/")
    text = QUICKSTART.sub(f"{shlex.quote(sys.executable)} {shlex.quote(str(stub))}", text)
    text = CONFIG.sub(lambda m: str(copy_config(m.group(1), tmp, block)), text)
    return OUTPUTS.sub(f"{tmp}/outputs/", text)


def commands(text: str, language: str) -> list[list[str]]:
    """The command lines of a shell text, each as argv (continuation lines joined, comments dropped)."""
    if language == "console":
        text = "\n".join(line[2:] for line in text.splitlines() if line.startswith("$ "))
    text = text.replace("\\\n", " ")
    return [argv for line in text.splitlines() if (argv := shlex.split(line, comments=True))]


def environment(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", TMPDIR=str(tmp))
    env.pop("PYTHONPATH", None)
    return env


def run(argv: list[str], tmp: Path, where: str, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, cwd=ROOT, env=environment(tmp), capture_output=True, text=True, timeout=TIMEOUT,
                          **kwargs)
    assert done.returncode == 0, f"{where} failed ({done.returncode}):\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done


def dry_parse(argv: list[str], block: Block, tmp: Path) -> None:
    """Parse a command line with its program's own argument parser, and check the configs it names."""
    program, args = argv[0], argv[1:]
    if Path(program).name == "torchrun":
        assert shutil.which(program, path=environment(tmp)["PATH"]), f"{block.id}: no {program}"
        args = args[args.index("-m"):]
        program = sys.executable
    if Path(program).name == "patchwrap":
        module, args = "patchwrap", args
    elif Path(program).name.startswith("python") and args[:1] == ["-m"]:
        module, args = args[1], args[2:]
    else:
        raise AssertionError(f"{block.id}: parse-only cannot parse {shlex.join(argv)}")
    done = run([sys.executable, "-c", DRY_PARSE, module, *args], tmp, f"{block.id}: parsing {shlex.join(argv)}")
    assert "doc-test: parsed" in done.stdout, f"{block.id}: {module} never parsed {args}"
    from patchwrap.finetune.config import load_config

    for arg in args:
        if arg.endswith((".yaml", ".yml")):
            load_config(arg)


@pytest.mark.parametrize("block", SHELL_BLOCKS, ids=[b.id for b in SHELL_BLOCKS])
def test_shell_block_runs(block: Block, tmp_path: Path):
    needs_data(block.code + "\n".join(block.get("setup")))
    code = shell_text(with_replacements(block, tmp_path), block, tmp_path)
    if block.get("parse-only"):
        lines = commands(code, block.language)
        assert lines, f"{block.id}: no command"
        for argv in lines:
            dry_parse(argv, block, tmp_path)
        return
    if block.language == "console":
        code = "\n".join(shlex.join(argv) for argv in commands(code, "console"))
    setup = [shell_text(line.replace("{tmp}", str(tmp_path)), block, tmp_path) for line in block.get("setup")]
    script = "\n".join(["set -euo pipefail", *setup, code])
    run(["bash", "-c", script], tmp_path, block.id)


@pytest.mark.parametrize("page", PYTHON_PAGES, ids=[str(p.relative_to(ROOT)) for p in PYTHON_PAGES])
def test_python_examples_run(page: Path, tmp_path: Path):
    """The page's Python blocks in order, in one namespace (a reader's session), in a process of their own."""
    parts = ["import sys", f"sys.path.insert(0, {str(ROOT / 'tests')!r})"]
    for block in (b for b in BLOCKS if b.page == page and b.language == "python"):
        assert not block.get("parse-only") and not block.get("config"), f"{block.id}: not for a Python block"
        needs_data(block.code + "\n".join(block.get("setup")))
        parts.append(f"# ---- {block.id}")
        parts += [line.replace("{tmp}", str(tmp_path)) for line in block.get("setup")]
        parts.append(with_replacements(block, tmp_path))
    script = tmp_path / f"{page.stem}_examples.py"
    script.write_text("\n".join(parts) + "\n")
    run([sys.executable, str(script)], tmp_path, f"{page.relative_to(ROOT)}'s Python examples ({script})")


def contained(shown: object, actual: object) -> bool:
    if isinstance(shown, dict):
        return isinstance(actual, dict) and all(k in actual and contained(v, actual[k]) for k, v in shown.items())
    return shown == actual


SHOWN = [b for b in BLOCKS if b.get("shows")]


@pytest.mark.parametrize("block", SHOWN, ids=[b.id for b in SHOWN])
def test_a_shown_file_matches_the_file(block: Block):
    (relative,) = block.get("shows")
    shown, actual = yaml.safe_load(block.code), yaml.safe_load((ROOT / relative).read_text())
    assert contained(shown, actual), f"{block.id} no longer shows {relative}: update the block"


def test_every_block_says_how_it_runs():
    """Blocks that run are shell or Python; a doc-test comment on any other block would be ignored."""
    for block in BLOCKS:
        if block.language not in (*SHELL, "python"):
            assert set(block.directives) <= {"shows", "note"}, f"{block.id}: a {block.language} block does not run"
        if block.language == "yaml":
            assert block.get("shows"), f"{block.id}: a YAML block names the file it shows (doc-test shows:)"


# ------------------------------------------------------------------------------------------------ links and names

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*$", re.M)
DOTTED = re.compile(r"(?<![\w.])patchwrap(?:\.[A-Za-z_]\w*)+(?::[A-Za-z_]\w*)?")
PATH = re.compile(r"(?<![\w./-])((?:patchwrap|adapters|evals|finetune|tests|docs|\.ci)/[\w./*-]*[\w*])")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    return {slug(h) for h in HEADING.findall(text)}


def resolves(name: str) -> bool:
    dotted, _, attribute = name.partition(":")
    parts = dotted.split(".")
    for n in range(len(parts), 0, -1):
        module = ".".join(parts[:n])
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if found:
            rest = parts[n:] + ([attribute] if attribute else [])
            if not rest:
                return True
            obj = importlib.import_module(module)
            for attr in rest:
                if not hasattr(obj, attr):
                    return False
                obj = getattr(obj, attr)
            return True
    return False


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_links_anchors_and_names_exist(page: Path):
    text = page.read_text()
    bad = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (page.parent / file).resolve() if file else page
        if not path.exists():
            bad.append(f"link {target}: no {path}")
        elif anchor and (path.suffix != ".md" or anchor not in anchors(path)):
            bad.append(f"link {target}: no heading #{anchor} in {path.name}")
    bad += [f"module or name {n}" for n in sorted(set(DOTTED.findall(text))) if not resolves(n)]
    for p in sorted(set(PATH.findall(text))):
        if not (list(ROOT.glob(p)) if "*" in p else (ROOT / p).exists()):
            bad.append(f"path {p}")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


CITED = re.compile(r"(?<![\w/.-])docs/([\w-]+\.md)(?:,? \"([^\"]+)\")?")


def test_docstrings_cite_only_what_the_repository_holds():
    """No module cites DESIGN.md or ADAPTERS.md (not in the repository); a cited docs/ page and its section exist."""
    bad = []
    for folder in ("patchwrap", "adapters", "evals", "finetune"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            text = path.read_text()
            where = path.relative_to(ROOT)
            bad += [f"{where}: cites {m}" for m in re.findall(r"\b(?:DESIGN|ADAPTERS)\.md", text)]
            for name, section in CITED.findall(text):
                page = ROOT / "docs" / name
                if not page.is_file():
                    bad.append(f"{where}: cites docs/{name}")
                elif section and slug(section) not in anchors(page):
                    bad.append(f"{where}: cites docs/{name} \"{section}\", which has no such heading")
    assert not bad, bad
