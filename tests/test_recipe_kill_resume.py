"""Crash safety of ``recipes/metaworld_recipe.py``: SIGKILL a tiny run once in each stage, resume, verify the files.

One run (BC, Best-of-N, 160 env steps in rounds of 8 decisions) is killed with SIGKILL at three fixed
points, each followed by ``resume=true``: while its demos are being collected (the stage's claim file is
written, its ``DONE`` marker is not), inside pretraining (after the first pretraining checkpoint), and
inside finetuning (after the first finetuning checkpoint, in the next critic fit). The last resume must
complete the run: a valid ``results.json`` with the full curve (pretrained + a point at each crossing of
40 env steps), every stage directory with its ``DONE`` marker, the finetuning checkpoint of the last
round, and no temporary files left behind. (``make stress`` kills 20 times, at seeded delays inside each of the
six stages in turn.)
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from tests.test_recipes import ROOT, TINY

TEMPORARY = re.compile(r"^\..+\.pid\d+\.")  # postbc.files' temporary names: .<name>.pid<PID>.<random>


def _in_progress(stage_dir: Path, marker: str) -> bool:
    """A build of this stage has written ``marker`` (a file name or glob) and not yet its DONE marker."""
    return any(any(d.glob(marker)) and not (d / "DONE").exists() for d in stage_dir.glob("*"))


def test_sigkill_in_each_stage_then_resume_completes(tmp_path: Path):
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = [sys.executable, "-m", "recipes.metaworld_recipe", *TINY, f"run_dir={run_dir}", f"cache_dir={cache}",
            "pretrain.method=bc", "finetune.method=best_of_n", "finetune.env_steps=160"]  # fmt: skip
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING"}
    ckpt = run_dir / "checkpoints" / "bc_seed0.pt"
    kill_points = {  # stage -> "the run is inside it now"
        "demos": lambda: _in_progress(cache / "demos", "CLAIM"),
        "pretrain": lambda: _in_progress(cache / "pretrain", "pretrain_ckpt.pt"),
        "finetune": lambda: ckpt.exists(),
    }
    for i, (stage, inside) in enumerate(kill_points.items()):
        log = tmp_path / f"run{i}.log"
        with log.open("w") as err:  # a file, not a pipe: a full pipe would stall the child
            proc = subprocess.Popen([*args, *(["resume=true"] if i else [])], cwd=ROOT, env=env,
                                    stdout=subprocess.DEVNULL, stderr=err)  # fmt: skip
        deadline = time.time() + 300
        while not inside() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        if stage == "finetune":
            time.sleep(0.3)  # inside the next critic fit
        killed = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert killed and inside(), f"could not kill inside {stage}: {log.read_text()[-2000:]}"
        assert not (run_dir / "results.json").exists()
    rounds_at_kill = torch.load(ckpt, weights_only=False)["finetuner"]["rounds"]
    assert rounds_at_kill < 5

    done = subprocess.run([*args, "resume=true"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((run_dir / "results.json").read_text())
    curve = results["runs"]["bc"]["0"]["curve"]
    steps = [p["env_steps"] for p in curve]
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] >= 160, steps
    assert [s // 40 for s in steps[1:5]] == [1, 2, 3, 4], steps  # one point per crossing of 40 env steps
    state = torch.load(ckpt, weights_only=False)  # written at the end of the run
    assert state["driver"]["env_steps"] == steps[-1] and state["pending"] is None
    assert state["finetuner"]["rounds"] > rounds_at_kill
    stage_dirs = [d for d in cache.glob("*/*") if d.is_dir()]
    assert {d.parent.name for d in stage_dirs} >= {"demos", "pretrain"}
    assert all((d / "DONE").exists() for d in stage_dirs), [str(d) for d in stage_dirs if not (d / "DONE").exists()]
    leftovers = [str(p) for p in tmp_path.rglob("*") if TEMPORARY.match(p.name)]  # a killed writer's temp files
    assert not leftovers, leftovers
