"""Every Python block in the README and docs/ runs as written: the blocks of one file run in order in one
namespace (a later block may use what an earlier one defined), in a scratch directory (they write ``data/``).
A snippet that stops working fails here. The shell blocks marked quick run in tests/test_docs_shell.py."""

import os
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def python_blocks(path: Path) -> list[str]:
    return BLOCK.findall(path.read_text())


DOCS_WITH_PYTHON = [p for p in DOCS if python_blocks(p)]


def test_the_block_finder_finds_the_readmes_snippet():
    (snippet,) = python_blocks(REPO / "README.md")
    assert "LIFTPolicy.from_pi05" in snippet and "select_action" in snippet


@pytest.mark.slow
@pytest.mark.parametrize("path", DOCS_WITH_PYTHON, ids=lambda p: p.relative_to(REPO).as_posix())
def test_python_blocks_run(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    namespace: dict = {"__name__": "__doc_snippet__"}
    for i, block in enumerate(python_blocks(path)):
        code = compile(block, f"{path.name}, python block {i + 1}", "exec")
        exec(code, namespace)  # the repository's own docs, nothing from outside
