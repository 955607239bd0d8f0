"""Does the finetuning ladder catch the bugs it is meant to catch? Mutation tests, run by hand.

Each mutant is one textual change to a copy of the source tree (the working tree's tracked and
untracked files, without ``.venv``, ``runs`` and caches): the entropy sign flipped, Best-of-N's argmax
over a critic that never trained, ``gamma`` used where a chunk needs ``gamma ** h``, the terminal flag
ignored. For each, the finetuning tests of ``make test`` run on the mutated copy with ``pytest -x``;
a mutant is *caught* when some test fails. The unmutated copy runs first and must pass.

Writes ``tools/results/ladder_mutants.json`` (per mutant: caught, the first failing test, wall).

Run::

    .venv/bin/python -m tools.ladder_mutants              # every mutant
    .venv/bin/python -m tools.ladder_mutants --only sac_gamma_not_gamma_h --no-baseline
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "tools" / "results" / "ladder_mutants.json"
TESTS = ["tests/test_dsrl.py", "tests/test_best_of_n.py", "tests/test_filtered_bc.py", "tests/test_chunk_ladder.py",
         "postbc/losses/dsrl.py", "postbc/losses/dsrl_na.py",
         "postbc/train/finetune_best_of_n.py", "postbc/train/finetune_filtered_bc.py"]
IGNORED = {".venv", "runs", ".git", ".pytest_cache", ".ruff_cache", "__pycache__", "wandb"}


@dataclass(frozen=True)
class Mutant:
    name: str
    bug: str  # the name for the bug class
    path: str
    old: str
    new: str


MUTANTS = [
    Mutant("na_entropy_bonus_sign", "entropy sign flip", "postbc/losses/dsrl_na.py",
           "loss_actor = (self._alpha * log_prob - q_pi).mean()",
           "loss_actor = (-self._alpha * log_prob - q_pi).mean()"),
    Mutant("sac_target_entropy_sign", "entropy sign flip", "postbc/losses/dsrl.py",
           "return float(noise_dim) * math.log(float(noise_bound))",
           "return -float(noise_dim) * math.log(float(noise_bound))"),
    Mutant("best_of_n_untrained_critic", "argmax over an untrained critic", "postbc/train/finetune_best_of_n.py",
           "num_updates = int(round(self.utd_ratio * batch.numel())) + prefit", "num_updates = 0"),
    Mutant("sac_gamma_not_gamma_h", "gamma instead of gamma^h", "postbc/losses/dsrl.py",
           "loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma**action_steps)",
           "loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)"),
    Mutant("na_gamma_not_gamma_h", "gamma instead of gamma^h", "postbc/losses/dsrl_na.py",
           "discount = torch.pow(gamma, steps.to(next_q.dtype))", "discount = gamma"),
    Mutant("best_of_n_gamma_not_gamma_h", "gamma instead of gamma^h", "postbc/train/finetune_best_of_n.py",
           "loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))", "pass"),
    Mutant("na_terminal_ignored", "terminal flag ignored", "postbc/losses/dsrl_na.py",
           "discount * (~terminated.bool()).to(next_q.dtype) * next_q", "discount * next_q"),
    Mutant("sac_terminal_ignored", "terminal flag ignored", "postbc/losses/dsrl.py",
           "gamma=gamma**action_steps)\n    if not bootstrap_truncated:\n        loss.set_keys(terminated=keys.DONE)",
           "gamma=gamma**action_steps)\n    loss.set_keys(terminated=keys.TRUNCATED if bootstrap_truncated else "
           "keys.DONE)"),
    Mutant("filtered_bc_keeps_failures", "return sign flip", "postbc/train/finetune_filtered_bc.py",
           "return None if hits.numel() == 0 else episode[: int(hits[0]) + 1]",
           "return episode if hits.numel() == 0 else None"),
    Mutant("filtered_bc_never_updates", "no policy update", "postbc/train/finetune_filtered_bc.py",
           "        if not new:  # the round's success rate is the driver's train_success_rate\n"
           "            return {\"updates\": 0}",
           "        if True:\n            return {\"updates\": 0}"),
    Mutant("cut_chunk_skips_later_transforms", "chunk reward unscaled where the episode ends inside",
           "postbc/transforms/execute_chunk.py", "        for transform in self._later_transforms():",
           "        for transform in []:"),
]  # fmt: skip


def copy_tree(dst: Path) -> None:
    shutil.copytree(ROOT, dst, ignore=lambda d, names: [n for n in names if n in IGNORED or n.endswith(".pt")])


def run_tests(tree: Path) -> tuple[bool, str, float]:
    """(passed, first failing test or "", wall seconds) of ``pytest -x`` on ``TESTS`` in ``tree``.

    The unit tests and doctests run first, the slow improvement tests (``improves_a_weak``) after them,
    so a mutant that a unit test catches costs seconds; together they are exactly ``TESTS``.
    """
    env = {**os.environ, "PYTHONPATH": str(tree), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    t = time.perf_counter()
    for selection in ("not improves_a_weak", "improves_a_weak"):
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-p", "no:cacheprovider", "-p", "no:warnings",
                               "-k", selection, *TESTS], cwd=tree, env=env, capture_output=True, text=True)  # fmt: skip
        if proc.returncode not in (0, 5):  # 5: nothing selected
            failed = re.findall(r"^FAILED (\S+)", proc.stdout, flags=re.M)
            return False, failed[0] if failed else proc.stdout[-300:], time.perf_counter() - t
    return True, "", time.perf_counter() - t


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", default=None, help="mutant names")
    parser.add_argument("--no-baseline", action="store_true", help="skip the unmutated run (re-running mutants)")
    args = parser.parse_args(argv)
    mutants = [m for m in MUTANTS if args.only is None or m.name in args.only]
    res = json.loads(OUT.read_text()) if OUT.exists() else {"mutants": {}}
    res["tests"] = TESTS  # the selection the mutants of this call run against
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "postbc"
        copy_tree(tree)
        probe = subprocess.run([sys.executable, "-c", "import postbc; print(postbc.__file__)"], cwd=tree,
                               env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True)  # fmt: skip
        if not probe.stdout.strip().startswith(str(tree)):
            raise RuntimeError(f"the copy's postbc is not the one imported: {probe.stdout!r} {probe.stderr[-300:]!r}")
        if not args.no_baseline:
            passed, first, wall = run_tests(tree)
            print(f"unmutated: {'pass' if passed else 'FAIL ' + first} ({wall:.0f} s)", flush=True)
            if not passed:
                raise SystemExit("the unmutated tree fails its tests; fix that first")
            res["unmutated_wall_s"] = wall
        for m in mutants:
            path = tree / m.path
            source = path.read_text()
            if source.count(m.old) != 1:
                raise ValueError(f"mutant {m.name}: {m.old!r} occurs {source.count(m.old)} times in {m.path}")
            path.write_text(source.replace(m.old, m.new))
            try:
                passed, first, wall = run_tests(tree)
            finally:
                path.write_text(source)
            res["mutants"][m.name] = {"bug": m.bug, "file": m.path, "caught": not passed, "failing_test": first,
                                      "wall_s": wall}  # fmt: skip
            print(f"{m.name:30s} {m.bug:34s} {'caught by ' + first if not passed else 'NOT CAUGHT'} ({wall:.0f} s)",
                  flush=True)  # fmt: skip
            OUT.parent.mkdir(parents=True, exist_ok=True)
            OUT.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
