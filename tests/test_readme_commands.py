"""Every command of the README's (and docs/*.md's) command blocks runs as written, on the `tiny` preset, in a
temporary folder: a command that stops working (a renamed flag, a step left out, a file the next command reads
and nobody writes) fails here, not on a new user's machine.

Commands run in their document's order, in one folder per document (later blocks read what earlier ones wrote,
as a reader following the page would). What is changed or left out, and why, is in SUBSTITUTE, SKIP and
RUN_END_TO_END below. The first command of each family (`synth`, `run`, `compare`, ...) runs in a real `reeflift`
process, the later ones in this one (`_run`). The README's run takes about 50 CPU s (compare and the TagLab export are
most of it); every docs page's commands are also parsed by the real argument parser.
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from reeflift.cli import build_parser, main as cli

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))]

# (pattern, replacement): bigger presets take minutes to generate (`small` about 2 min here), `tiny` ~15 s.
SUBSTITUTE = [(r"--preset (small|standard)\b", "--preset tiny")]

# (pattern on the command, why it is not run here): each is covered elsewhere, named in the reason.
SKIP = [
    (r"^reeflift serve\b", "the service stack: tests/worker/test_serve.py starts and stops it"),
    (r"^reeflift client (?!--help)", "needs the service stack running with its key: tests/api/test_client_cli.py and "
                                     "tests/worker/ run these commands against a served API"),
    (r"^reeflift detector train\b", "a CPU training of 20 epochs (70-130 s an epoch on tiny): "
                                    "tests/test_detection_train.py trains for a few steps"),
    (r"^reeflift detector info det\.pt\b", "reads the checkpoint of the skipped training: tests/test_detection_train.py"),
    (r"^reeflift fpointnet train\b.*--epochs 20", "a CPU training of 20 epochs: tests/test_fpointnet.py trains briefly"),
    (r"^reeflift demo\b", "`make demo` starts the service stack: tests/worker/test_serve.py"),
]

# A syntax line, not a command: placeholders in capitals (DIR, SURVEY, S), {a,b} choices, [optional] parts.
PLACEHOLDER = re.compile(r"(^|[\s/=])([A-Z][A-Z_]*\b(?![.:])|\{[^}]*,[^}]*\}|\[[^\]]*\])")


def _blocks(text: str) -> list[str]:
    """The fenced code blocks of a document, but diagrams (a Mermaid graph's `reeflift --> core` is no command)."""
    return [body for lang, body in re.findall(r"^```([a-z]*)\n(.*?)^```", text, re.S | re.M) if lang != "mermaid"]


def commands(doc: str) -> list[tuple[str, str | None]]:
    """(command as the document writes it, why it is skipped or None), in order; continuation lines joined,
    comments dropped. Only lines that run `reeflift` count (file listings and bench scripts are not)."""
    out = []
    for block in _blocks((ROOT / doc).read_text()):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"^(\.venv/bin/)?python -m reeflift ", "reeflift ", line.strip())
            line = re.sub(r"^\.venv/bin/python -m reeflift ", "reeflift ", line)
            if not line.startswith("reeflift "):
                continue
            words = shlex.split(line, comments=True)
            cmd = shlex.join(words)
            why = next((reason for pat, reason in SKIP if re.search(pat, cmd)), None)
            if why is None and PLACEHOLDER.search(cmd[len("reeflift "):]):
                why = "a syntax line with placeholders, not a command"
            out.append((cmd, why))
    return out


# Deterministic generators run once per session: the same `synth ...` command in two documents is copied.
_synth_cache: dict[str, Path] = {}


# The command families (`synth`, `run`, `compare`, ...) whose first command has run in a real `reeflift` process.
_ran_as_a_process: set[str] = set()


def _run(cmd: str, cwd: Path, cache_root: Path) -> subprocess.CompletedProcess:
    """The command run in `cwd`: the first of each command family (`reeflift synth`, `reeflift run`, ...) in a real
    `reeflift` process, as a reader's shell runs it; the later ones by the CLI's `main` in this process, since what
    the document asks of them is the command's, not the interpreter's (a fresh `reeflift` start is ~3 s of CPU
    importing torch and Open3D, most of this test when each of its commands paid it). An exception out of an
    in-process command fails the test with its traceback."""
    for pat, rep in SUBSTITUTE:
        cmd = re.sub(pat, rep, cmd)
    words = shlex.split(cmd)
    out_dir = words[words.index("--out") + 1] if "--out" in words else None
    cacheable = words[1] == "synth" and out_dir is not None and (len(words) < 3 or words[2] in ("--preset", "evolve"))
    if cacheable and cmd in _synth_cache and not (cwd / out_dir).exists():
        shutil.copytree(_synth_cache[cmd], cwd / out_dir, symlinks=True)
        return subprocess.CompletedProcess(words, 0, "(copied from the same command of an earlier document)", "")
    if words[1] not in _ran_as_a_process:
        _ran_as_a_process.add(words[1])
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
        r = subprocess.run([sys.executable, "-m", "reeflift", *words[1:]], cwd=cwd, env=env, capture_output=True,
                           text=True, timeout=400)
    else:
        r = _run_in_process(words, cwd)
    if cacheable and r.returncode == 0:
        keep = cache_root / f"synth-{len(_synth_cache)}"
        shutil.copytree(cwd / out_dir, keep, symlinks=True)
        _synth_cache[cmd] = keep
    return r


def _run_in_process(words: list[str], cwd: Path) -> subprocess.CompletedProcess:
    out, err, here = io.StringIO(), io.StringIO(), os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = cli(words[1:])
            except SystemExit as exc:  # argparse: --help, a usage error
                code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(words, code, out.getvalue(), err.getvalue())


def test_the_readme_has_commands_and_says_what_it_skips():
    cmds = commands("README.md")
    ran = [c for c, why in cmds if why is None]
    assert len(ran) >= 12, ran  # the quick start and "Colonies over time" at least
    assert any(c.startswith("reeflift synth detections reef1/") for c in ran)  # the step that was missing
    assert all(why for c, why in cmds if c.startswith("reeflift client sites")), "client commands need the stack"


DOCS_WITH_COMMANDS = [d for d in DOCS if any(why is None for _, why in commands(d))]
# Run end to end: the README (what a new user follows first). docs/change.md's block is the README's "Colonies
# over time" again with oracle boxes and other folder names: running it too doubles the test's time (compare and
# the TagLab export are most of it), so the docs' commands are parsed instead (below), which catches a renamed or
# removed subcommand or flag but not a step left out.
RUN_END_TO_END = ["README.md"]


@pytest.mark.parametrize("doc", DOCS)
def test_every_command_of_the_docs_parses(doc):
    parser = build_parser()
    for cmd, why in commands(doc):
        # a syntax line is no command, whatever else it is skipped for (a `client` line needs the stack too)
        if why == "a syntax line with placeholders, not a command" or PLACEHOLDER.search(cmd[len("reeflift "):]):
            continue
        try:
            parser.parse_args(shlex.split(cmd)[1:])
        except SystemExit as exc:
            if exc.code not in (0, None):  # --help exits 0
                pytest.fail(f"{doc}: `{cmd}` does not parse (exit {exc.code})")


@pytest.mark.slow
@pytest.mark.parametrize("doc", RUN_END_TO_END)
def test_every_command_of_the_document_runs_as_written(doc, tmp_path_factory, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    work = tmp_path_factory.mktemp(re.sub(r"\W", "_", doc))
    cache = tmp_path_factory.getbasetemp() / "synth-cache"
    cache.mkdir(exist_ok=True)
    for cmd, why in commands(doc):
        if why is not None:
            continue
        r = _run(cmd, work, cache)
        assert r.returncode == 0, f"{doc}: `{cmd}` exited {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        assert "Traceback" not in r.stderr, f"{doc}: `{cmd}`:\n{r.stderr[-3000:]}"
        assert "//" not in re.sub(r"\w+://", "", r.stdout), f"{doc}: `{cmd}` printed a path with //:\n{r.stdout}"
