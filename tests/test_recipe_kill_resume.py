"""Crash safety of ``recipes/metaworld_recipe.py``: SIGKILL a tiny run once in each stage, resume, verify the files.

One run (BC, Best-of-N, 160 env steps in rounds of 8 decisions) is killed with SIGKILL at three fixed
points, each followed by ``resume=true``: while its demos are being collected (the stage's claim file is
written, its ``DONE`` marker is not), inside pretraining (after the first pretraining checkpoint), and
inside finetuning (after the first finetuning checkpoint, in the next critic fit). The last resume must
complete the run: a valid ``results.json`` with the full curve (pretrained + a point at each crossing of
40 env steps), every stage directory with its ``DONE`` marker, the finetuning checkpoint of the last
round, and no temporary files left behind. (``make stress`` kills 20 times, at seeded delays inside each of the
six stages in turn.)

The four runs are processes of the standard library's fork server with the recipe preloaded, so the ~8 s
of importing torch, TorchRL, Meta-World and Hydra are paid once, not once per run; each run is still its own
process, killed with SIGKILL, and resumes from nothing but the files the killed one left.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import runpy
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.test_recipes import ROOT, TINY

TEMPORARY = re.compile(r"^\..+\.pid\d+\.")  # postbc.files' temporary names: .<name>.pid<PID>.<random>


def _in_progress(stage_dir: Path, marker: str) -> bool:
    """A build of this stage has written ``marker`` (a file name or glob) and not yet its DONE marker."""
    return any(any(d.glob(marker)) and not (d / "DONE").exists() for d in stage_dir.glob("*"))


def _recipe_main(argv: list[str], log: str) -> None:
    """Run ``python -m recipes.metaworld_recipe *argv`` in this (forked) process, stdout dropped, stderr to ``log``."""
    with open(os.devnull, "w") as out, open(log, "w") as err:  # files, not pipes: a full pipe would stall the run
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
    os.chdir(ROOT)
    sys.argv = ["metaworld_recipe", *argv]
    runpy.run_module("recipes.metaworld_recipe", run_name="__main__")  # as ``-m`` runs it (Hydra finds its configs)


def _start(ctx, argv: list[str], log: Path):
    proc = ctx.Process(target=_recipe_main, args=(argv, str(log)))
    proc.start()
    return proc


@pytest.mark.learning
def test_sigkill_in_each_stage_then_resume_completes(tmp_path: Path, monkeypatch):
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = [*TINY, f"run_dir={run_dir}", f"cache_dir={cache}", "pretrain.method=bc", "finetune.method=best_of_n",
            "finetune.env_steps=160"]  # fmt: skip
    monkeypatch.setenv("RL_LOGGING_LEVEL", "WARNING")  # read when the fork server imports TorchRL
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["recipes.metaworld_recipe", "metaworld", "matplotlib.pyplot", __name__])  # lazy imports
    ckpt = run_dir / "checkpoints" / "bc_seed0.pt"
    kill_points = {  # stage -> "the run is inside it now"
        "demos": lambda: _in_progress(cache / "demos", "CLAIM"),
        "pretrain": lambda: _in_progress(cache / "pretrain", "pretrain_ckpt.pt"),
        "finetune": lambda: ckpt.exists(),
    }
    for i, (stage, inside) in enumerate(kill_points.items()):
        log = tmp_path / f"run{i}.log"
        proc = _start(ctx, [*args, *(["resume=true"] if i else [])], log)
        deadline = time.time() + 300
        while not inside() and proc.is_alive() and time.time() < deadline:
            time.sleep(0.01)
        if stage == "finetune":
            time.sleep(0.3)  # inside the next critic fit
        killed = proc.is_alive()
        proc.kill()  # SIGKILL
        proc.join()
        assert killed and inside(), f"could not kill inside {stage}: {log.read_text()[-2000:]}"
        assert not (run_dir / "results.json").exists()
    rounds_at_kill = torch.load(ckpt, weights_only=True)["finetuner"]["rounds"]
    assert rounds_at_kill < 5

    log = tmp_path / "done.log"
    done = _start(ctx, [*args, "resume=true"], log)
    done.join(timeout=600)
    assert done.exitcode == 0, log.read_text()[-2000:]
    results = json.loads((run_dir / "results.json").read_text())
    curve = results["runs"]["bc"]["0"]["curve"]
    steps = [p["env_steps"] for p in curve]
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] >= 160, steps
    assert [s // 40 for s in steps[1:5]] == [1, 2, 3, 4], steps  # one point per crossing of 40 env steps
    state = torch.load(ckpt, weights_only=True)  # written at the end of the run
    assert state["driver"]["env_steps"] == steps[-1] and state["pending"] is None
    assert state["finetuner"]["rounds"] > rounds_at_kill
    stage_dirs = [d for d in cache.glob("*/*") if d.is_dir()]
    assert {d.parent.name for d in stage_dirs} >= {"demos", "pretrain"}
    assert all((d / "DONE").exists() for d in stage_dirs), [str(d) for d in stage_dirs if not (d / "DONE").exists()]
    leftovers = [str(p) for p in tmp_path.rglob("*") if TEMPORARY.match(p.name)]  # a killed writer's temp files
    assert not leftovers, leftovers
