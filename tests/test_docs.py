"""Every ```python block of README.md and docs/*.md runs as written.

Each block is executed on its own, in a fresh namespace, in a temporary working directory
(blocks that write files write there), with torch's default generator seeded. A block that
needs a file of the repository finds it through ``REPO`` in its namespace only when it says so;
blocks are meant to be self-contained. Fenced blocks in other languages (text, toml, bash) are
not executed. ``<!-- no-test -->`` on the line before a fence skips that block (say why there);
``<!-- slow -->`` runs it in the slow tier only (``pytest -m slow``).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.cpu_only(reason="the docs' code blocks run as written, on torch's CPU default device")
REPO = Path(__file__).resolve().parents[1]
_FENCE = re.compile(r"^```python[^\n]*\n(.*?)^```", re.S | re.M)


def _blocks() -> list:
    out = []
    for md in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        text = md.read_text(encoding="utf-8")
        for m in _FENCE.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
            if "no-test" in before:
                continue
            name = md.relative_to(REPO).as_posix()
            marks = [pytest.mark.slow] if "slow" in before else []
            out.append(pytest.param(name, line, m.group(1), marks=marks, id=f"{name}:{line}"))
    return out


BLOCKS = _blocks()


def test_the_docs_have_python_blocks():
    assert len(BLOCKS) >= 5  # the extraction works (README and the docs have examples)


@pytest.mark.parametrize("source, line, code", BLOCKS)
def test_docs_code_block_runs(source, line, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    torch.manual_seed(0)
    namespace = {"__name__": f"docs_block_{Path(source).stem}_{line}", "REPO": REPO}
    compiled = compile(code, f"{source}:{line}", "exec")
    cwd = os.getcwd()
    try:
        exec(compiled, namespace)  # noqa: S102 - the point of this test
    finally:
        os.chdir(cwd)
