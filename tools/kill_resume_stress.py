"""kill -9 a tiny recipe run inside each of its stages in turn, resume after each kill, check the end.

The run (``recipes/metaworld_recipe.py`` on the test suite's tiny config: BC and PostBC, DSRL-NA
finetuning) has six stages in order: demos, BC pretraining, BC finetuning, the PostBC ensemble, PostBC
pretraining, PostBC finetuning. An unkilled run is first timed, stage by stage. Kill ``i`` targets stage
``i mod 6``: the run is started (``resume=true`` after the first start), watched until it is inside that
stage, then killed with SIGKILL after a delay drawn uniformly in [0, 0.9 x that stage's duration] from
a seeded generator. "Inside" is read from the files the killed process itself wrote: for the cached
stages its claim file (``CLAIM`` with its pid, no ``DONE`` yet), so every such kill lands while the
claim is held; for finetuning a checkpoint it wrote. When the next target lies behind the run (after
a PostBC finetuning kill), the run is resumed to completion and checked, and a fresh run directory
with a fresh stage cache takes over. Each kill is logged with its target, delay and the stage found
on disk at the kill. Every run must complete with ``results.json`` valid (a curve per method), no
temporary file of a dead writer left, every stage directory with its ``DONE`` marker, and end bit-exact where
the unkilled run ended: the same curves, the same tensors in every finetuning checkpoint (the policy, critics,
optimizers, replay rows and torch generator; :func:`without_global_generators`) and in every cached stage
output (SHA-256 over each tensor's name, dtype, shape and bytes; :func:`tools.stage_hashes.tensor_hash`). The
tiny run's policies do not succeed (its curves are zeros), so the weights carry the comparison. Results:
``tools/results/kill_resume_stress.json``.

Run (``make stress``; not part of ``make test``)::

    .venv/bin/python -m tools.kill_resume_stress --kills 20 --seed 0
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from postbc.files import atomic_write_json
from tests.test_recipes import TINY  # the test suite's tiny config
from tools.stage_hashes import stage_files, tensor_hash

ROOT = Path(__file__).resolve().parent.parent

OUT = ROOT / "tools" / "results" / "kill_resume_stress.json"
TEMPORARY = re.compile(r"^\..+\.pid\d+\.")


METHODS = ("bc", "postbc")  # the run's pretraining methods, in the order the recipe runs them
STAGES = ("demos", "bc: pretraining", "bc: finetuning", "postbc: ensemble", "postbc: pretraining",
          "postbc: finetuning")  # fmt: skip
CACHED = {"demos": "demos", "postbc: ensemble": "ensemble", "bc: pretraining": "pretrain",
          "postbc: pretraining": "pretrain"}  # fmt: skip
POLL_S = 0.01
# DSRL-NA at tiny sizes: the finetuner whose resume is bit-exact on one local env (it checkpoints at the end of an
# episode and restarts its collection there, as a resumed process does); Best-of-N and DPPO resume from fresh
# episodes, so their runs after a kill inside an episode differ from an unkilled one
FINETUNE = ["finetune.method=dsrl_na", "finetune.dsrl.warmup_steps=16", "finetune.dsrl.hidden=16",
            "finetune.dsrl.num_layers=1", "finetune.dsrl.utd_ratio=0.25"]  # fmt: skip


def stage_reached(run_dir: Path, cache: Path) -> tuple[str, str]:
    """``(stage, label)``: the stage a run has reached from the files on disk, one of STAGES or "all results
    written", and the log's label for it, which adds " (before its first checkpoint)" to a finetuning stage whose
    checkpoint does not exist yet and " + claim" while a cache stage's builder holds its claim without ``DONE``."""
    done = {s.name: sum((d / "DONE").exists() for d in s.iterdir()) for s in cache.iterdir()} if cache.exists() else {}
    claimed = cache.exists() and any((d / "CLAIM").exists() and not (d / "DONE").exists()
                                     for s in cache.iterdir() for d in s.iterdir())  # fmt: skip
    pending = [m for m in METHODS if m not in finished_methods(run_dir)]
    if not pending:
        return "all results written", "all results written"
    method, note = pending[0], ""
    if not done.get("demos"):
        stage = "demos"  # the demos serve every method
    elif method == "postbc" and not done.get("ensemble"):
        stage = f"{method}: ensemble"
    elif done.get("pretrain", 0) < METHODS.index(method) + 1:  # one pretrain stage per method so far
        stage = f"{method}: pretraining"
    else:
        stage = f"{method}: finetuning"
        if not (run_dir / "checkpoints" / f"{method}_seed0.pt").exists():
            note = " (before its first checkpoint)"
    return stage, f"{stage}{note}{' + claim' if claimed else ''}"


def finished_methods(run_dir: Path) -> set[str]:
    """Methods with a row in ``results.json`` (the file lists every method from its first write on)."""
    results = run_dir / "results.json"
    return {m for m, r in json.loads(results.read_text())["runs"].items() if r} if results.exists() else set()


def position(run_dir: Path, cache: Path) -> int:
    """Index in STAGES of the stage the run is at (len(STAGES) once every result is written)."""
    stage, _ = stage_reached(run_dir, cache)
    return STAGES.index(stage) if stage in STAGES else len(STAGES)


def inside(stage: str, pid: int, started: float, run_dir: Path, cache: Path) -> bool:
    """Process ``pid`` (started at ``started``) is inside ``stage``, by the files it wrote itself."""
    if stage in CACHED:
        root = cache / CACHED[stage]
        for d in root.iterdir() if root.exists() else ():
            try:
                claim = json.loads((d / "CLAIM").read_text() or "{}")
            except (OSError, json.JSONDecodeError):  # not written yet, or mid-write
                continue
            if claim.get("pid") == pid and not (d / "DONE").exists():
                return position(run_dir, cache) == STAGES.index(stage)
        return False
    method = stage.split(":")[0]
    ckpt = run_dir / "checkpoints" / f"{method}_seed0.pt"
    try:
        fresh = ckpt.stat().st_mtime >= started
    except OSError:
        return False
    return fresh and method not in finished_methods(run_dir)


def time_stages(command: list[str], env: dict, run_dir: Path) -> tuple[float, dict[str, float]]:
    """Wall time of an unkilled run and the seconds it spent inside each stage."""
    cache = Path(f"{run_dir}_cache")
    seen: dict[str, list[float]] = {}
    t0 = time.time()
    proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while proc.poll() is None:
        now = time.time()
        for stage in STAGES:
            if inside(stage, proc.pid, t0, run_dir, cache):
                seen.setdefault(stage, [now, now])[1] = now
        time.sleep(POLL_S)
    if proc.returncode != 0:
        raise SystemExit(f"the unkilled run exited {proc.returncode}: {command}")
    missing = [s for s in STAGES if s not in seen]
    if missing:
        raise SystemExit(f"the unkilled run was never seen inside {missing}")
    return time.time() - t0, {s: b - a for s, (a, b) in seen.items()}


def leftovers(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if TEMPORARY.match(p.name))


def check_complete(run_dir: Path) -> dict[str, int]:
    """A finished run: a curve of >= 2 points per method in ``results.json``; returns the points per method."""
    results = json.loads((run_dir / "results.json").read_text())
    curves = {m: len(r["0"]["curve"]) for m, r in results["runs"].items()}
    if sorted(curves) != sorted(METHODS) or min(curves.values()) < 2:
        raise SystemExit(f"{run_dir}: incomplete results {curves}")
    return curves


def fingerprint(run_dir: Path) -> dict:
    """What a finished run built: its curves, a hash of every finetuning checkpoint's tensors and of every cached
    stage output's (wall times, losses and other plain values left out)."""
    results = json.loads((run_dir / "results.json").read_text())
    checkpoints = {p.name: tensor_hash(without_global_generators(torch.load(p, weights_only=True)))
                   for p in sorted((run_dir / "checkpoints").glob("*.pt"))}  # fmt: skip
    return {
        "curves": {m: r["0"]["curve"] for m, r in sorted(results["runs"].items())},
        "checkpoints": checkpoints,
        "stages": stage_files(Path(f"{run_dir}_cache")),
    }


def without_global_generators(ckpt: dict) -> dict:
    """A checkpoint without NumPy's and Python's global generator states: after a resume they differ from an
    unkilled run's while every weight, optimizer moment, replay row and the torch generator agree (what draws from
    them after the restore is not traced; nothing that the finetuning learns from does)."""
    return {**ckpt, "rng": {k: v for k, v in ckpt.get("rng", {}).items() if k not in ("numpy", "python")}}


def differences(run: dict, reference: dict) -> list[str]:
    """The entries of a run's :func:`fingerprint` that differ from the unkilled run's."""
    return [f"{part}/{name}" for part in ("curves", "checkpoints", "stages")
            for name in sorted(set(run[part]) | set(reference[part]))
            if run[part].get(name) != reference[part].get(name)]  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log, completed = [], []
    landed = dict.fromkeys((*STAGES, "all results written"), 0)  # kills per stage found on disk
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def command(run_dir: Path, resume: bool) -> list[str]:
            return [sys.executable, "-m", "recipes.metaworld_recipe", *TINY, f"run_dir={run_dir}",
                    f"cache_dir={run_dir}_cache", f"pretrain.method=[{','.join(METHODS)}]", *FINETUNE,
                    "finetune.env_steps=160", *(["resume=true"] if resume else [])]  # fmt: skip

        def finish(run_dir: Path, resume: bool) -> None:
            done = subprocess.run(command(run_dir, resume), cwd=ROOT, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                raise SystemExit(f"{run_dir}: the resume to completion failed:\n{done.stderr[-3000:]}")
            record(run_dir)

        def record(run_dir: Path) -> None:
            points = check_complete(run_dir)
            diff = differences(fingerprint(run_dir), reference)
            completed.append({"run": run_dir.name, "curve_points": points, "differs_from_unkilled": diff})
            print(f"{run_dir.name} completed: {'bit-exact with the unkilled run' if not diff else diff}", flush=True)

        total_s, durations = time_stages(command(tmp / "timing", False), env, tmp / "timing")
        reference = fingerprint(tmp / "timing")
        if sorted(reference["checkpoints"]) != [f"{m}_seed0.pt" for m in METHODS] or not reference["stages"]:
            raise SystemExit(f"the unkilled run left nothing to compare: {reference}")
        print(f"an unkilled run takes {total_s:.1f} s; inside each stage: "
              + ", ".join(f"{s} {d:.1f} s" for s, d in durations.items()), flush=True)  # fmt: skip
        runs, run_dir, resume = 0, tmp / "run0", False
        while len(log) < args.kills:
            target = STAGES[len(log) % len(STAGES)]
            cache = Path(f"{run_dir}_cache")
            if position(run_dir, cache) > STAGES.index(target):  # the run is past the target: finish it, start anew
                finish(run_dir, resume)
                runs += 1
                run_dir, resume = tmp / f"run{runs}", False
                continue
            delay = rng.uniform(0.0, 0.9 * durations[target])
            started = time.time()
            proc = subprocess.Popen(command(run_dir, resume), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)  # fmt: skip
            while proc.poll() is None and not inside(target, proc.pid, started, run_dir, cache):
                if time.time() - started > 600:
                    proc.kill()
                    raise SystemExit(f"run {runs} did not reach {target} within 600 s: {command(run_dir, resume)}")
                time.sleep(POLL_S)
            entered = time.time()
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                stage, label = stage_reached(run_dir, cache)
                landed[stage] += 1
                log.append({"kill": len(log), "run": runs, "target": target, "delay_s": round(delay, 2),
                            "entered_after_s": round(entered - started, 2), "stage": label})  # fmt: skip
                print(f"kill {len(log):2d}: run {runs}, target {target}, {delay:5.2f} s after entering it, "
                      f"on disk: {log[-1]['stage']}", flush=True)  # fmt: skip
                resume = True
                continue
            if proc.returncode != 0:
                raise SystemExit(f"run {runs} exited {proc.returncode}: {command(run_dir, resume)}")
            record(run_dir)  # ended before its kill
            runs += 1
            run_dir, resume = tmp / f"run{runs}", False
        finish(run_dir, resume)
        stray = leftovers(tmp)
        unfinished = [str(d.relative_to(tmp)) for c in tmp.glob("*_cache") for st in c.iterdir()
                      for d in st.iterdir() if not (d / "DONE").exists()]  # fmt: skip
        targets = {s: sum(k["target"] == s for k in log) for s in STAGES}
        out = {"kills": log, "kills_per_target": targets, "kills_landed_per_stage": landed,
               "kills_with_claim_held": sum(k["stage"].endswith("+ claim") for k in log),
               "completed_runs": completed, "stray_temporaries": stray, "stage_dirs_without_done": unfinished,
               "seed": args.seed, "unkilled_run_s": round(total_s, 1),
               "stage_seconds": {s: round(d, 2) for s, d in durations.items()},
               "unkilled_curves": reference["curves"],
               "passed": not stray and not unfinished and not any(c["differs_from_unkilled"] for c in completed),
               "finished": time.ctime()}  # fmt: skip
    print(json.dumps({k: v for k, v in out.items() if k not in ("kills", "completed_runs")}, indent=1))
    atomic_write_json(OUT, out)
    if not out["passed"]:
        raise SystemExit("kill/resume stress failed (see the JSON)")


if __name__ == "__main__":
    main()
