"""kill -9 a tiny recipe run at seeded points across its stages, resume after each kill, check the end.

The run (``recipes/metaworld_recipe.py`` on the test suite's tiny config: BC and PostBC, Best-of-N
finetuning) is first timed unkilled (T seconds). Then it is started, killed with SIGKILL after a
delay drawn uniformly in [0.5, T] s from a seeded generator, and restarted with ``resume=true``,
``--kills`` times; a run that finishes before its kill is followed by a fresh run directory and a
fresh stage cache, so the kills keep landing in every stage. Each kill is logged with its delay and
the stage the run had reached (from the files on disk: demos, ensemble, pretrain weights,
finetuning checkpoint). A last ``resume=true`` must then
complete: ``results.json`` valid with a curve per method, no temporary file of a dead writer left,
every stage directory with its ``DONE`` marker. Results: ``benchmarks/results/kill_resume_stress.json``.

Run (``make stress``; not part of ``make test``)::

    .venv/bin/python -m benchmarks.kill_resume_stress --kills 20 --seed 0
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

from recipes.common import atomic_write_json
from tests.test_recipes import TINY  # the test suite's tiny config

ROOT = Path(__file__).resolve().parent.parent

OUT = ROOT / "benchmarks" / "results" / "kill_resume_stress.json"
TEMPORARY = re.compile(r"^\..+\.pid\d+\.")


METHODS = ("bc", "postbc")  # the run's pretraining methods, in the order the recipe runs them


def stage_reached(run_dir: Path, cache: Path) -> str:
    """The stage the kill interrupted, from the files on disk: "<method>: <stage>" ("+ claim" while a cache
    stage's builder held its claim file without having written ``DONE``)."""
    done = {s.name: sum((d / "DONE").exists() for d in s.iterdir()) for s in cache.iterdir()} if cache.exists() else {}
    claimed = cache.exists() and any((d / "CLAIM").exists() and not (d / "DONE").exists()
                                     for s in cache.iterdir() for d in s.iterdir())  # fmt: skip
    results = run_dir / "results.json"
    finished = json.loads(results.read_text())["runs"] if results.exists() else {}
    pending = [m for m in METHODS if not finished.get(m)]  # the file lists every method from the first write on
    if not pending:
        return "all results written"
    method = pending[0]
    if (run_dir / "checkpoints" / f"{method}_seed0.pt").exists():
        stage = "finetuning"
    elif not done.get("demos"):
        stage = "demos"
    elif method == "postbc" and not done.get("ensemble"):
        stage = "ensemble"
    elif done.get("pretrain", 0) < METHODS.index(method) + 1:  # one pretrain stage per method so far
        stage = "pretraining"
    else:
        stage = "finetuning (before its first checkpoint)"
    return f"{method}: {stage}{' + claim' if claimed else ''}"


def leftovers(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if TEMPORARY.match(p.name))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log, runs = [], 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def command(run_dir: Path, resume: bool) -> list[str]:
            return [sys.executable, "-m", "recipes.metaworld_recipe", *TINY, f"run_dir={run_dir}",
                    f"cache_dir={run_dir}_cache", f"pretrain.method=[{','.join(METHODS)}]", "finetune.method=best_of_n",
                    "finetune.env_steps=160", *(["resume=true"] if resume else [])]  # fmt: skip

        t0 = time.perf_counter()
        subprocess.run(command(tmp / "timing", False), cwd=ROOT, env=env, check=True, capture_output=True)
        max_delay = time.perf_counter() - t0
        print(f"an unkilled run takes {max_delay:.1f} s", flush=True)
        run_dir, resume = tmp / f"run{runs}", False
        while len(log) < args.kills:
            cache = Path(f"{run_dir}_cache")
            delay = rng.uniform(0.5, max_delay)
            proc = subprocess.Popen(command(run_dir, resume), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)  # fmt: skip
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                log.append({"kill": len(log), "run": runs, "delay_s": round(delay, 2),
                            "stage": stage_reached(run_dir, cache)})  # fmt: skip
                print(f"kill {len(log):2d}: run {runs}, after {delay:5.2f} s, {log[-1]['stage']}", flush=True)
                resume = True
                continue
            if proc.returncode != 0:
                raise SystemExit(f"run {runs} exited {proc.returncode} after a resume: {command(run_dir, resume)}")
            runs += 1  # finished before its kill: a fresh run directory (the cache stays)
            run_dir, resume = tmp / f"run{runs}", False
        final = subprocess.run(command(run_dir, resume), cwd=ROOT, env=env, capture_output=True, text=True)
        if final.returncode != 0:
            raise SystemExit(f"the final resume failed:\n{final.stderr[-3000:]}")
        cache = Path(f"{run_dir}_cache")
        results = json.loads((run_dir / "results.json").read_text())
        curves = {m: len(r["0"]["curve"]) for m, r in results["runs"].items()}
        stray = leftovers(tmp)
        unfinished = [str(d.relative_to(tmp)) for c in tmp.glob("*_cache") for st in c.iterdir()
                      for d in st.iterdir() if not (d / "DONE").exists()]  # fmt: skip
        passed = not stray and not unfinished and all(n >= 2 for n in curves.values())
        out = {"kills": log, "completed_runs": runs + 1, "curve_points": curves, "stray_temporaries": stray,
               "stage_dirs_without_done": unfinished, "seed": args.seed, "unkilled_run_s": round(max_delay, 1),
               "passed": passed, "finished": time.ctime()}  # fmt: skip
    print(json.dumps({k: v for k, v in out.items() if k != "kills"}, indent=1))
    atomic_write_json(OUT, out)
    if not out["passed"]:
        raise SystemExit("kill/resume stress failed (see the JSON)")


if __name__ == "__main__":
    main()
