"""The docs cannot rot: every tutorial script runs as written, and the site builds with warnings as errors.

Each tutorial is executed once from the repository root as its own ``__main__`` module, in fresh globals
(``runpy.run_path``, what ``python docs/tutorials/<name>.py`` does), inside the test process: torch,
tensordict and TorchRL are already imported there, which saves ~8 s of CPU per tutorial, and an import
the script forgets still fails (its globals start empty). The global RNG and thread count are restored
afterwards. The script's own asserts check its claims (the generative families keep both modes, the
finetuners lift the weak policy). The build runs Sphinx with ``-W``, so a
docstring that does not parse, a missing page or a broken internal link fails the test.
"""

from __future__ import annotations

import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("*.py"))
EXPECTED_OUTPUT = {  # a line each tutorial prints when it reaches its end
    "own_data.py": "rollout (2, 50)",
    "file_formats.py": "PostBC from reach.hdf5",
    "policies.py": "tokens",
    "dppo.py": "DPPO",
    "best_of_n.py": "Best-of-16",
    "dsrl.py": "DSRL-SAC",
    "coverage_toy.py": "PostBC - BC, sparse half",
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


@pytest.fixture
def isolated_torch_state(monkeypatch):
    """The tutorial runs from the repository root with one torch thread; RNG and threads restored after."""
    import torch

    rng, threads = torch.get_rng_state(), torch.get_num_threads()
    monkeypatch.chdir(ROOT)
    torch.set_num_threads(1)
    yield
    torch.set_rng_state(rng)
    torch.set_num_threads(threads)


@pytest.mark.learning
@pytest.mark.parametrize("script", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(script: Path, isolated_torch_state, capsys):
    runpy.run_path(str(script.relative_to(ROOT)), run_name="__main__")
    out = capsys.readouterr().out
    assert EXPECTED_OUTPUT[script.name] in out, out[-2000:]


@pytest.mark.learning
def test_docs_build_without_warnings(tmp_path: Path):
    done = run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "docs",
                str(tmp_path / "site")], timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    for page in ("index", "concepts", "tutorials/own_data", "results", "api/modules"):
        assert (tmp_path / "site" / f"{page}.html").exists(), page
    api = (tmp_path / "site" / "api" / "modules.html").read_text()
    assert 'id="postbc.modules.DiffusionPolicy"' in api  # the reference is generated from the docstrings
    # the math submodules' derivations are on the API pages, and MathJax is served from the site itself
    losses = (tmp_path / "site" / "api" / "losses.html").read_text()
    assert "The action-space TD target carries no entropy bonus" in losses and 'class="math' in losses
    assert 'src="../_static/mathjax/tex-chtml.js"' in losses and "cdn.jsdelivr" not in losses
    assert (tmp_path / "site" / "_static" / "mathjax" / "tex-chtml.js").exists()
    # TorchRL's classes link to its docs through the committed inventories (docs/make_inventories.py)
    transforms = (tmp_path / "site" / "api" / "transforms.html").read_text()
    transform_page = "https://docs.pytorch.org/rl/stable/reference/generated/torchrl.envs.transforms.Transform.html"
    assert f'href="{transform_page}' in transforms


def test_every_results_row_links_a_study_page():
    """docs/results.md is an index of one-line claims: each table row links an existing page of docs/studies/."""
    text = (ROOT / "docs" / "results.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| claim |")]
    assert len(rows) >= 20, "the results table lost its rows"
    for row in rows:
        pages = re.findall(r"\]\((studies/[^)#]+\.md)", row)
        assert pages, f"docs/results.md: a row links no study page: {row[:100]}"
        for page in pages:
            assert (ROOT / "docs" / page).exists(), f"docs/results.md links a missing page {page}"
        assert len(row) <= 400, f"docs/results.md: a row is {len(row)} characters (a one-line claim): {row[:100]}"
