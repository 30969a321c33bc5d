"""User docs: `mkdocs build --strict` passes, and the quick start's tested commands run.

A fenced ```bash block in docs/quickstart.md preceded by the line ``<!-- tested -->`` is
"tested": every ``nnctl ...`` command in it is run here, in order, in a temporary folder, and
must exit 0 and print something within COMMAND_TIMEOUT seconds. (An HTML comment, not an
info-string word like ```bash tested: Python-Markdown does not render a fence with a second
word.)
"""
import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(ROOT, "docs")
QUICKSTART = os.path.join(DOCS, "quickstart.md")
COMMAND_TIMEOUT = 60
MARKER = "<!-- tested -->"


def quickstart_blocks(path: str) -> list[list[str]]:
    """The commands of each tested block (continuation lines joined, comments dropped)."""
    lines = open(path).read().splitlines()
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].strip() != MARKER:
            i += 1
            continue
        i += 1
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines) or lines[i].strip() != "```bash":
            raise AssertionError(f"{path}:{i + 1}: {MARKER} must precede a ```bash block")
        i += 1
        cmds, cur = [], ""
        while i < len(lines) and lines[i].strip() != "```":
            raw = lines[i]
            text = "" if raw.lstrip().startswith("#") else re.sub(r"\s+#.*$", "", raw).rstrip()
            if text.endswith("\\"):
                cur += text[:-1] + " "
            else:
                cur = " ".join((cur + text).split())
                if cur:
                    cmds.append(cur)
                cur = ""
            i += 1
        blocks.append(cmds)
    return blocks


def _argv(cmd: str) -> list[str]:
    argv = shlex.split(cmd)
    exe = shutil.which("nnctl")
    return ([exe] if exe else [sys.executable, "-m", "nnctl"]) + argv[1:]


def test_quickstart_marks_its_commands_as_tested():
    blocks = quickstart_blocks(QUICKSTART)
    cmds = [c for b in blocks for c in b]
    assert len(blocks) >= 3 and len(cmds) >= 5
    assert all(c.startswith("nnctl ") for c in cmds), cmds


def test_quickstart_commands_run(tmp_path, monkeypatch, capsys):
    """Each tested command through ``nnctl``'s main() in this process (the imports are paid
    once), in order, in a temporary folder; one also through the installed script."""
    from nnctl.main import main

    monkeypatch.chdir(tmp_path)
    cmds = [c for b in quickstart_blocks(QUICKSTART) for c in b]
    for cmd in cmds:
        t0 = time.monotonic()
        rc = main(shlex.split(cmd)[1:])
        out, err = capsys.readouterr()
        assert rc == 0, f"`{cmd}` exited {rc}:\n{err[-2000:]}"
        assert out.strip(), f"`{cmd}` printed nothing"
        assert time.monotonic() - t0 < COMMAND_TIMEOUT, f"`{cmd}` took too long"
    script = next((c for c in cmds if c.startswith("nnctl simulate")), cmds[0])
    r = subprocess.run(_argv(script), capture_output=True, text=True, timeout=COMMAND_TIMEOUT)
    assert r.returncode == 0, f"`{script}` exited {r.returncode}:\n{r.stderr[-2000:]}"
    # what the page promises about the sweep: its files, and that the grid sees the 4 points
    assert (tmp_path / "sweep.csv").exists() and (tmp_path / "sweep.png").exists()
    assert main(shlex.split("sweep --grid fig-5.10 --out sweep.csv --dry-run")) == 0
    out = capsys.readouterr().out
    assert out.startswith("160 points, 156 to run, 4 already"), out


def test_index_quick_start_is_the_readme_s():
    def first_bash(path):
        m = re.search(r"```bash\n(.*?)```", open(path).read(), re.S)
        return m.group(1)

    readme = first_bash(os.path.join(ROOT, "README.md"))
    assert first_bash(os.path.join(DOCS, "index.md")) == readme, (
        "docs/index.md's first ```bash block must be the README's two commands:\n" + readme)


def test_tested_block_parser(tmp_path):
    p = tmp_path / "q.md"
    p.write_text("x\n\n```bash\nnnctl no\n```\n" + MARKER + "\n\n```bash\n# note\n"
                 "nnctl a --b \\\n    --c  # why\nnnctl d\n```\n")
    assert quickstart_blocks(str(p)) == [["nnctl a --b --c", "nnctl d"]]
    p.write_text(MARKER + "\ntext\n")
    with pytest.raises(AssertionError):
        quickstart_blocks(str(p))


def test_mkdocs_build_strict(tmp_path):
    for mod, pkg in (("mkdocs", "mkdocs"), ("mkdocstrings", "mkdocstrings[python]"),
                     ("mkdocstrings_handlers.python", "mkdocstrings[python]")):
        try:
            found = importlib.util.find_spec(mod) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            pytest.skip(f"{pkg} is not installed (pip install mkdocs 'mkdocstrings[python]')")
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict", "-f",
           os.path.join(ROOT, "mkdocs.yml"), "-d", str(tmp_path / "site")]
    if importlib.util.find_spec("material") is None:
        cmd += ["-t", "mkdocs"]            # mkdocs-material is optional
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180, env=env)
    assert r.returncode == 0, r.stderr[-4000:]
    site = tmp_path / "site"
    for page in ("index.html", "quickstart.html", "sweep.html", "api.html",
                 "results/table-5.1.html"):
        assert (site / page).exists(), page
    api = (site / "api.html").read_text()
    for ident in ("firmware_py.executive.Executive", "firmware_py.controllers.base.Controller",
                  "drivers.base.Encoder", "lab.sweep.run_sweep"):
        assert f'id="{ident}"' in api, ident
    assert not (tmp_path / "site" / "site").exists()
