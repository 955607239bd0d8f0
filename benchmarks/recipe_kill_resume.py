"""Crash-safety check of ``recipes/metaworld.py``: SIGKILL a tiny run mid-finetuning, resume, verify the files.

A subprocess runs the recipe (BC, Best-of-N, 10 rounds); once its finetuning checkpoint appears it is
killed with SIGKILL inside the next critic fit. ``resume=true`` must then complete the run: a valid
``results.json`` with the full curve (pretrained + 10 rounds), the checkpoint of the last round, and
no temporary files left behind. It takes two recipe start-ups (over a minute on the shared 2-core
machine), so it is a script, not a unit test.

Run::

    .venv/bin/python benchmarks/recipe_kill_resume.py
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.test_recipes import TINY  # noqa: E402  (the smoke test's tiny budgets)


def main() -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="recipe_kill_"))
    run_dir, cache = tmp / "run", tmp / "cache"
    args = [sys.executable, str(ROOT / "recipes" / "metaworld.py"), *TINY, f"run_dir={run_dir}", f"cache_dir={cache}",
            "pretrain.method=bc", "finetune.method=best_of_n", "finetune.env_steps=320"]  # fmt: skip
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING"}
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run_dir / "checkpoints" / "bc_seed0.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert ckpt.exists(), "no finetuning checkpoint appeared"
    time.sleep(0.3)  # inside the next critic fit
    killed = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed, "the run finished before it could be killed; raise finetune.env_steps"
    rounds_at_kill = torch.load(ckpt, weights_only=False)["state"]["rounds"]
    assert not (run_dir / "results.json").exists()
    done = subprocess.run([*args, "resume=true"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((run_dir / "results.json").read_text())
    curve = results["runs"]["bc"]["0"]["curve"]
    assert len(curve) == 11 and curve[-1]["env_steps"] > curve[1]["env_steps"] > 0  # pretrained + 10 rounds
    assert torch.load(ckpt, weights_only=False)["state"]["rounds"] == 9  # written after round 10's collection
    leftovers = [str(p) for p in tmp.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".tmp-")]
    assert not leftovers, leftovers
    out = {"ok": True, "rounds_at_kill": rounds_at_kill, "curve_points": len(curve), "run_dir": str(run_dir),
           "wall_time_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
