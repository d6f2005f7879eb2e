"""The README cannot rot: its recipes run as written, and every option it names exists.

Every fenced ```sh / ```bash / ```console / ```python block of README.md runs, in order, in one
temporary folder, so that later blocks use the files earlier ones made. The two set-up commands
(indented, not fenced) are left out: CI runs them itself (`.ci/run`), and a test checks they are
unchanged. The Radish recipe reads `intel-corrected.log.gz` from that folder; the test puts the first
scans of the real log there (a simulated log when the data is missing outside CI), so it stays cheap.

Every `slam-ogm SUBCOMMAND --flag` in the README and in the documents it links to is checked against
the real parser (`slam_ogm.app.cli.build_parser`), and every `--flag` of the README against the options
of some sub-command: a renamed option fails here before anything runs.
"""

from __future__ import annotations

import argparse
import gzip
import itertools
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from slam_ogm.app.cli import build_parser
from slam_ogm.io.locate import find_data

from .data import in_ci

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHELL = ("sh", "bash", "console")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.DOTALL | re.MULTILINE)
INLINE = re.compile(r"`([^`\n]+)`")
COMMAND = re.compile(r"(?:slam-ogm|python3? -m slam_ogm)[ \t]+([a-z]+)((?:[ \t]+[^\s;|&#)`]+)*)")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
RADISH_LOG = "intel-corrected.log.gz"
RADISH_SCANS = 150  # first scans of the real log the Radish recipe maps in the test


def blocks(text: str) -> list[tuple[str, str]]:
    """(language, code) of every fenced block, in order."""
    return [(m.group(1), m.group(2)) for m in FENCE.finditer(text)]


def links(doc: Path) -> list[Path]:
    """The files and folders inside the repository that a Markdown document links to."""
    targets = [t for t in re.findall(r"\]\(([^)#\s]+)", doc.read_text()) if "://" not in t]
    return [(doc.parent / t).resolve() for t in targets]


def documents() -> list[Path]:
    """The README and every Markdown document reachable from it by links (a folder: its README.md)."""
    docs, todo = [], [README]
    while todo:
        doc = todo.pop(0)
        if doc in docs or not doc.is_file():
            continue
        docs.append(doc)
        for path in links(doc):
            path = path / "README.md" if path.is_dir() else path
            if path.suffix == ".md" and ROOT in path.parents:
                todo.append(path)
    return docs


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def command_flags(text: str) -> list[tuple[str, str]]:
    """(sub-command, --flag) of every `slam-ogm SUB ...` in the shell blocks and inline code of `text`."""
    pieces = [code for lang, code in blocks(text) if lang in SHELL]
    prose = FENCE.sub("", text)
    pieces += INLINE.findall(prose)
    pieces += [line for line in prose.splitlines() if line.startswith("    ")]  # indented commands
    found = []
    for piece in pieces:
        for m in COMMAND.finditer(piece.replace("\\\n", " ")):
            found += [(m.group(1), flag) for flag in FLAG.findall(m.group(2))]
    return found


def test_every_documented_option_exists():
    subs = subparsers(build_parser())
    wrong = []
    for doc in documents():
        text = doc.read_text()
        for sub, flag in command_flags(text):
            if sub not in subs:
                wrong.append(f"{doc.relative_to(ROOT)}: 'slam-ogm {sub}' is no sub-command")
            elif flag not in subs[sub]._option_string_actions:
                wrong.append(f"{doc.relative_to(ROOT)}: 'slam-ogm {sub}' has no option {flag}")
    text = README.read_text()
    prose = "\n".join([FENCE.sub("", text)] + [code for lang, code in blocks(text) if lang in SHELL])
    every = set().union(*(s._option_string_actions for s in subs.values()))
    wrong += [f"README.md: no sub-command has an option {flag}" for flag in sorted(set(FLAG.findall(prose)) - every)]
    assert not wrong, "\n".join(sorted(set(wrong)))


def test_documents_exist():
    # a REPORT.md is written by `slam-ogm experiment`, with links to the figures of its own run
    missing = [f"{doc.relative_to(ROOT)} links to {path}, which does not exist"
               for doc in documents() if doc.name != "REPORT.md" for path in links(doc) if not path.exists()]
    assert not missing, "\n".join(missing)
    text = README.read_text()
    assert len(text.splitlines()) <= 200, "README.md is over 200 lines: move the detail to a linked document"
    pictures = re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", text)
    assert len(pictures) == 1, f"README.md should show one picture, shows {pictures}"
    assert (ROOT / pictures[0]).stat().st_size <= 200_000, f"{pictures[0]} is over 200 KB"


def test_setup_commands_unchanged():
    """The README's test command is the one CI runs; the demo's differs only in what it installs and runs."""
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    indented = [line.strip() for line in README.read_text().splitlines() if line.startswith("    python3 -m venv")]
    assert indented == [ci.replace('-q -e ".[test]" && pytest', "-e . && slam-ogm demo"), ci]


def radish_log(folder: Path) -> None:
    """The first RADISH_SCANS scans of the real intel log as folder/intel-corrected.log.gz (a simulated log
    without the data, outside CI)."""
    source = find_data("radish", RADISH_LOG)
    if source is None:
        if in_ci():
            pytest.fail(f"reference data radish/{RADISH_LOG} not found; CI must have it", pytrace=False)
        run_shell(f"slam-ogm simulate --world cave --seconds 15 --seed 1 --out {RADISH_LOG}", folder)
        return
    kept, scans = [], 0
    with gzip.open(source, "rt") as f:
        for line in f:
            kept.append(line)
            scans += line.startswith("FLASER ")
            if scans == RADISH_SCANS:
                break
    with gzip.open(folder / RADISH_LOG, "wt") as f:
        f.writelines(kept)


def environment() -> dict:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # this venv's slam-ogm
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env.setdefault("MPLBACKEND", "Agg")
    return env


def run_shell(code: str, folder: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=folder, env=environment(), text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, check=False)


def run_python(code: str, folder: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=folder, env=environment(), text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, check=False)


def expected_outputs(lang: str, code: str) -> list[str]:
    """The files a block says it writes: a map's four files, a bag, a run's folder."""
    if lang == "python":
        return [f"{p}.{s}" for p in re.findall(r"\.save\(\"([^\"]+)\"\)", code) for s in ("pgm", "yaml", "png", "npz")]
    out = []
    for line in code.splitlines():
        words = shlex.split(line, comments=True)
        if len(words) < 2 or words[0] != "slam-ogm":
            continue
        opts = dict(itertools.pairwise(words))
        if words[1] == "map":
            out += [f"{opts['--out']}.{s}" for s in ("pgm", "yaml", "png", "npz")]
        elif words[1] == "run":
            out += [f"{opts.get('--out', 'run_output')}/report.md"]
        elif words[1] == "simulate":
            out.append(opts["--out"])
        if "--out-bag" in opts:
            out.append(opts["--out-bag"])
    return out


@pytest.mark.slow
def test_readme_recipes_run(tmp_path):
    runnable = [(lang, code) for lang, code in blocks(README.read_text()) if lang in SHELL + ("python",)]
    assert runnable, "README.md has no fenced command or Python block"
    radish_log(tmp_path)
    for n, (lang, code) in enumerate(runnable, 1):
        done = run_python(code, tmp_path) if lang == "python" else run_shell(code, tmp_path)
        tail = "\n".join(done.stdout.splitlines()[-25:])
        assert done.returncode == 0, f"README block {n} ({lang}) failed with status {done.returncode}:\n{code}\n{tail}"
        missing = [p for p in expected_outputs(lang, code) if not (tmp_path / p).exists()]
        assert not missing, f"README block {n} ({lang}) did not write {missing}:\n{code}\n{tail}"
