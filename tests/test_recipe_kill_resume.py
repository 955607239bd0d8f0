"""Crash safety of ``recipes/metaworld.py``: SIGKILL a tiny run mid-finetuning, resume, verify the files.

A subprocess runs the recipe (BC, Best-of-N, 320 env steps in rounds of 8 decisions); once its
finetuning checkpoint appears it is killed with SIGKILL inside the next critic fit. ``resume=true``
must then complete the run: a valid ``results.json`` with the full curve (pretrained + a point at
each crossing of 80 env steps), the checkpoint of the last round, the cached stages reused rather
than rebuilt, and no temporary files left behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from tests.test_recipes import ROOT, TINY


def test_sigkill_mid_finetuning_then_resume_completes(tmp_path: Path):
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = [sys.executable, str(ROOT / "recipes" / "metaworld.py"), *TINY, f"run_dir={run_dir}", f"cache_dir={cache}",
            "pretrain.method=bc", "finetune.method=best_of_n", "finetune.env_steps=320"]  # fmt: skip
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING"}
    log = tmp_path / "first_run.log"
    with log.open("w") as err:  # a file, not a pipe: a full pipe would stall the child
        proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
    ckpt = run_dir / "checkpoints" / "bc_seed0.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert ckpt.exists(), f"no finetuning checkpoint appeared: {log.read_text()[-2000:]}"
    time.sleep(0.3)  # inside the next critic fit
    killed = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed, "the run finished before it could be killed; raise finetune.env_steps"
    rounds_at_kill = torch.load(ckpt, weights_only=False)["finetuner"]["rounds"]
    assert rounds_at_kill < 5 and not (run_dir / "results.json").exists()
    stage_dirs = sorted(p for p in cache.glob("*/*") if (p / "DONE").exists())

    done = subprocess.run([*args, "resume=true"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((run_dir / "results.json").read_text())
    curve = results["runs"]["bc"]["0"]["curve"]
    steps = [p["env_steps"] for p in curve]
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] >= 320, steps
    assert [s // 80 for s in steps[1:5]] == [1, 2, 3, 4], steps  # one point per crossing of 80 env steps
    state = torch.load(ckpt, weights_only=False)  # written at the end of the run
    assert state["driver"]["env_steps"] == steps[-1] and state["pending"] is None
    assert state["finetuner"]["rounds"] > rounds_at_kill
    assert sorted(p for p in cache.glob("*/*") if (p / "DONE").exists()) == stage_dirs  # demos, bc weights reused
    leftovers = [str(p) for p in tmp_path.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".tmp-")]
    assert not leftovers, leftovers
