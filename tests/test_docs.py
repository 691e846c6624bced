"""The documentation: the site builds, its code runs, and every public name and command is in it."""

from __future__ import annotations

import importlib.util
import inspect
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import occtoolbox
from occtoolbox.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def test_every_public_name_is_documented():
    targets = set(re.findall(r"^::: ([\w.]+)", (DOCS / "reference" / "api.md").read_text(), re.M))
    missing, undocumented = [], []
    for name in occtoolbox.__all__:
        if name == "__version__":
            continue
        obj = getattr(occtoolbox, name)
        module = getattr(obj, "__module__", "")
        if f"{module}.{name}" not in targets and module not in targets:
            missing.append(name)
        if not inspect.getdoc(obj):
            undocumented.append(name)
    assert not missing, f"not in docs/reference/api.md: {missing}"
    assert not undocumented, f"no docstring: {undocumented}"


def test_cli_page_lists_every_command_and_option():
    page = (DOCS / "cli.md").read_text()
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, command in sub.choices.items():
        assert f"## `occtoolbox {name}`" in page, name
        for action in command._actions:
            for option in action.option_strings:
                assert option in page, (name, option)


def test_getting_started_runs_as_written():
    text = (DOCS / "getting-started.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) >= 6
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"getting-started.md block {i + 1}", "exec"), namespace)


def test_gallery_shows_every_example():
    page = (DOCS / "examples" / "index.md").read_text()
    scripts = sorted(p.stem for p in (DOCS / "examples").glob("*.py") if not p.stem.startswith("_"))
    assert len(scripts) >= 4
    for stem in scripts:
        assert f"{stem}.py" in page and f"{stem}.png" in page, stem
        assert (DOCS / "examples" / f"{stem}.png").is_file(), stem


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None
                    or importlib.util.find_spec("mkdocstrings") is None,
                    reason="the docs extra is not installed")
def test_site_builds_strictly(tmp_path):
    mkdocs = shutil.which("mkdocs")
    command = [mkdocs] if mkdocs else [sys.executable, "-m", "mkdocs"]
    result = subprocess.run([*command, "build", "--strict", "-d", str(tmp_path / "site")],
                            cwd=ROOT, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "site" / "reference" / "api" / "index.html").is_file()
