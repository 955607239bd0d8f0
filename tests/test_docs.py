"""The docs cannot rot: every tutorial script runs as written, and the site builds with warnings as errors.

Each tutorial is executed once, in a fresh interpreter from the repository root, exactly as a reader
would run it (``python docs/tutorials/<name>.py``); its own asserts check its claims (the generative
families keep both modes, the finetuners lift the weak policy). The build runs Sphinx with ``-W``, so a
docstring that does not parse, a missing page or a broken internal link fails the test.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("*.py"))
EXPECTED_OUTPUT = {  # a line each tutorial prints when it reaches its end
    "own_data.py": "rollout (2, 50)",
    "policies.py": "tokens",
    "finetuning.py": "Best-of-16",
    "dsrl.py": "DSRL-SAC",
}


def run(args: list[str], timeout: int) -> subprocess.CompletedProcess:
    # one torch thread, like the rest of the suite (tiny networks: more threads only oversubscribe the cores)
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING", "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    return subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def test_every_tutorial_is_tested_and_in_the_docs():
    assert sorted(p.name for p in TUTORIALS) == sorted(EXPECTED_OUTPUT)
    pages = " ".join(p.read_text() for p in (ROOT / "docs" / "tutorials").glob("*.md"))
    for script in TUTORIALS:
        assert f"{{literalinclude}} {script.name}" in pages, f"no tutorial page shows {script.name}"


@pytest.mark.parametrize("script", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(script: Path):
    done = run([sys.executable, str(script.relative_to(ROOT))], timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert EXPECTED_OUTPUT[script.name] in done.stdout, done.stdout[-2000:]


def test_docs_build_without_warnings(tmp_path: Path):
    done = run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "docs",
                str(tmp_path / "site")], timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    for page in ("index", "concepts", "tutorials/own_data", "results", "api/modules"):
        assert (tmp_path / "site" / f"{page}.html").exists(), page
    api = (tmp_path / "site" / "api" / "modules.html").read_text()
    assert 'id="postbc.modules.DiffusionPolicy"' in api  # the reference is generated from the docstrings
