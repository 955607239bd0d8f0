"""Fingerprints of what the recipe builds, to show that a code move changed no number (run by hand).

Runs, each in a fresh temporary folder and through the public command lines only:

* two recipe cells (``python -m recipes.metaworld_recipe``: push-v3 with 5 demos at expert noise 0.3 and
  pick-place-v3 with 5 demos at noise 0.1; BC and PostBC, seed 0, small step counts, no finetuning), and
  hashes every cached stage output (ensemble annotation, pretrained policy): SHA-256 over each tensor's name,
  dtype, shape and bytes, in key order, so neither the pickling nor the stages' wall-time statistics enter;
* ``python -m recipes.demo --quick`` and hashes its printed output with the wall-time lines removed.

Writes ``--out`` (JSON: the commit, the commands, the hashes). ``--against FILE`` compares with an earlier
output and exits 1 on any difference, naming the stage.

Run (baseline before a move, then after it)::

    .venv/bin/python -m tools.stage_hashes --out tools/results/stage_hashes_baseline.json
    .venv/bin/python -m tools.stage_hashes --out /tmp/after.json --against tools/results/stage_hashes_baseline.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
CELLS = {
    "push-v3_d5_n0.3": ["env.task=push-v3", "demos.num=5", "demos.noise_std=0.3"],
    "pick-place-v3_d5_n0.1": ["env.task=pick-place-v3", "demos.num=5", "demos.noise_std=0.1"],
}
SMALL = ["pretrain.method=[bc,postbc]", "finetune.method=none", "seeds=[0]", "pretrain.steps=300",
         "posterior.steps=300", "posterior.num_members=8", "eval.episodes=2", "progress=false", "logger.backend=none"]


def tensor_hash(obj, h=None, prefix: str = "") -> str:
    """SHA-256 of every tensor in a nested dict/list (name, dtype, shape, bytes); other leaves are skipped."""
    top = h is None
    h = h or hashlib.sha256()
    if isinstance(obj, dict):
        for k in sorted(obj, key=str):
            tensor_hash(obj[k], h, f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            tensor_hash(v, h, f"{prefix}/{i}")
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"{prefix}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")  # (numel,) bytes of 0-dim too
    # other leaves (loss values, wall times, steps per second) are not weights: left out
    return h.hexdigest() if top else ""


def stage_files(cache: Path) -> dict[str, str]:
    """``{"<stage>/<method or ->/seed<k>": hash}`` of every finished stage under a recipe cache."""
    out = {}
    for done in sorted(cache.glob("*/*/DONE")):
        d = done.parent
        inputs = json.loads((d / "inputs.json").read_text())
        label = f"{d.parent.name}/{inputs.get('method', '-')}/seed{inputs.get('seed', '-')}"
        files = sorted(p for p in d.iterdir() if p.suffix == ".pt")
        for f in files:
            obj = torch.load(f, weights_only=True, map_location="cpu")  # the stages write tensors and plain values
            out[f"{label}/{f.name}"] = tensor_hash(obj if isinstance(obj, dict) else {"obj": obj})
    return out


def run(cmd: list[str], cwd: Path) -> str:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return res.stdout


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--against", type=Path, default=None)
    args = parser.parse_args(argv)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {"commit": commit, "small": SMALL, "cells": {}, "demo": None}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cell in CELLS.items():
            run_dir, cache = Path(tmp) / name, Path(tmp) / name / "cache"
            cmd = [sys.executable, "-m", "recipes.metaworld_recipe", *cell, *SMALL, f"run_dir={run_dir}",
                   f"cache_dir={cache}"]  # fmt: skip
            run(cmd, ROOT)
            result["cells"][name] = {"command": " ".join(cmd[1:]), "stages": stage_files(cache)}
            print(name, json.dumps(result["cells"][name]["stages"], indent=1), flush=True)
        text = run([sys.executable, "-m", "recipes.demo", "--quick", "--out", str(Path(tmp) / "demo")], ROOT)
        timed = r"\bin \d+ s\b|finished in|wall|\d{4}-\d\d-\d\d \d\d:\d\d:\d\d"  # wall times, log timestamps
        kept = [line for line in text.splitlines() if not re.search(timed, line)]
        kept = [line.replace(tmp, "<tmp>") for line in kept]
        result["demo"] = {"lines": len(kept), "sha256": hashlib.sha256("\n".join(kept).encode()).hexdigest()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["demo"]))
    if args.against is not None:
        base = json.loads(args.against.read_text())
        diffs = [f"demo output ({base['demo']['sha256'][:12]} -> {result['demo']['sha256'][:12]})"
                 for _ in [0] if base["demo"] != result["demo"]]  # fmt: skip
        for name, cell in base["cells"].items():
            now = result["cells"].get(name, {}).get("stages", {})
            diffs += [f"{name}: {k}" for k, v in cell["stages"].items() if now.get(k) != v]
            diffs += [f"{name}: {k} (new)" for k in now if k not in cell["stages"]]
        print("identical" if not diffs else "DIFFERENT:\n  " + "\n  ".join(diffs))
        raise SystemExit(1 if diffs else 0)


if __name__ == "__main__":
    main()
