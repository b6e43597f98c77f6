"""The shell blocks of the README and docs/ that are marked quick (a ``<!-- test: quick -->`` line just above
the fence) run as written, in order, in one scratch directory, with their budgets shrunk by the
substitutions below (each of which must still match, so a changed command cannot slip past its shrink) and
trackio off for ``lerobot-train`` (no tracking server in a test). A quick block that stops working fails
here. Unmarked blocks are set-up, the suite or jobs of hours. Run from the project's venv (its ``.venv``)."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
QUICK = re.compile(r"^<!-- test: quick -->\n```(?:bash|sh)\n(.*?)^```", re.S | re.M)
SHELL = re.compile(r"^```(?:bash|sh)\n", re.M)
# FFmpeg's log lines ("[mov,mp4,... @ 0x55d0...] moov atom not found") and trackio's login note.
NOISE = re.compile(r"\[[\w,]+ @ 0x[0-9a-f]+\][^\n]*|moov atom[^\n]*|Not logged in[^\n]*")

# The budgets the docs give, and what the test runs instead: the same commands at a few steps.
SHRINK = {
    "--num_episodes=20": "--num_episodes=2",
    "--steps=2000": "--steps=4",
    "--batch_size=16": "--batch_size=2",
    "--eval.n_episodes=10": "--eval.n_episodes=1",
    "--strategy.max_rollouts=3": "--strategy.max_rollouts=1",
}
# Added: what a test must not start on a shared machine, a tracking server (so "Not logged in" is checked
# with tracking off, the case where it must not appear).
EXTRA = {"lerobot-train": ["--trackio.enable=false"]}


def quick_blocks(path: Path) -> list[str]:
    return QUICK.findall(path.read_text())


def commands(block: str) -> list[list[str]]:
    """A block's commands, one per logical line (backslash continuations joined), comments dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    return [shlex.split(line, comments=True) for line in joined.splitlines() if line.split("#")[0].strip()]


def shrunk(argv: list[str], used: set[str]) -> list[str]:
    out = []
    for arg in argv:
        if arg in SHRINK:
            used.add(arg)
            arg = SHRINK[arg]
        out.append(arg)
    return out + EXTRA.get(Path(argv[0]).name, [])


DOCS_WITH_QUICK = [p for p in DOCS if quick_blocks(p)]


def test_the_readmes_quick_start_is_marked_and_the_finder_sees_it():
    text = (REPO / "README.md").read_text()
    blocks = quick_blocks(REPO / "README.md")
    assert len(blocks) == 3 and len(SHELL.findall(text)) == 5  # + set-up and the 3-hour main job
    firsts = [commands(b)[0][0] for b in blocks]
    assert firsts == [".venv/bin/lift-dagger", "lift-collect", "lerobot-rollout"]
    assert commands("a --x=1 \\\n    --y 2  # why\n# note\nb\n") == [["a", "--x=1", "--y", "2"], ["b"]]


@pytest.mark.slow
@pytest.mark.parametrize("path", DOCS_WITH_QUICK, ids=lambda p: p.relative_to(REPO).as_posix())
def test_quick_shell_blocks_run(path, tmp_path):
    # The docs' paths are relative to a checkout with its venv: the scratch directory is one.
    (tmp_path / "configs").symlink_to(REPO / "configs")
    (tmp_path / ".venv").symlink_to(Path(sys.prefix))
    venv_bin = str(Path(sys.executable).parent)
    env = {
        **os.environ,
        "PATH": venv_bin + os.pathsep + os.environ.get("PATH", ""),  # an activated venv, as the docs assume
        "HF_HUB_OFFLINE": "1",
        "PYTHONUNBUFFERED": "1",
    }
    used: set[str] = set()
    for i, block in enumerate(quick_blocks(path)):
        for argv in commands(block):
            cmd = shrunk(argv, used)
            proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
            assert proc.returncode == 0, (
                f"{path.name}, quick block {i + 1}: {shlex.join(cmd)} exited {proc.returncode}\n"
                f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
            )
            # Quiet by default: no FFmpeg log lines among the progress bars, no tracker login with it off.
            noise = NOISE.findall(proc.stdout + proc.stderr)
            assert not noise, f"{shlex.join(cmd)} printed {noise[:3]}"
    if path.name == "README.md":
        assert used == set(SHRINK)  # every shrink still matches the README's commands
        # What the chain made: the trained checkpoint and the rollout's D_f (lerobot-eval: its exit code).
        assert (tmp_path / "outputs/train/lift_book/checkpoints/last/pretrained_model/config.json").is_file()
        assert (tmp_path / "outputs/sim_robot/online/meta/info.json").is_file()
