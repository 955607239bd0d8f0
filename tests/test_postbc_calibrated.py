"""The PostBC-calibrated study's report: the reported phase's hierarchical paired bootstrap, the pre-registered
targets' verdicts, the solved-within-k plot, and the tuning phase's selection, on synthetic unit results."""

from __future__ import annotations

import copy
import doctest
import json

import numpy as np
import pytest

from postbc.files import atomic_write_json
from studies import postbc_calibrated as pc

CONFIGS = 20
IDS = list(range(1_000_000, 1_000_000 + CONFIGS))


def coverage(first: list, tries: int, ids=IDS) -> dict:
    """A unit's ``own`` / ``ceiling`` entry from its per-configuration first successes (None: never)."""
    ks = [2**i for i in range(int(np.log2(tries)) + 1)]
    within = {str(k): float(np.mean([f is not None and f < k for f in first])) for k in ks}
    return {"first_success": first, "solved_within": within, "ceiling": within[str(tries)],
            "config_ids": list(ids), "tries": tries}  # fmt: skip


def first_successes(solved: int) -> list:
    """The first ``solved`` configurations succeed (at tries 0, 1, 2, 3, 0, ...), the others never."""
    return [c % 4 if c < solved else None for c in range(CONFIGS)]


def result(task, cell, method, seed, split, pass1, solved, ceiling_solved=None, tries=16, ids=IDS) -> dict:
    """One synthetic unit result: pass@1 ``pass1``, ``solved`` (``ceiling_solved``) of 20 configurations solved."""
    return {"task": task, "cell": cell, "method": method, "seed": seed, "split": split,
            "pass@1": {"env_steps": 0, "success_rate": pass1}, "episodes": 100,
            "own": coverage(first_successes(solved), tries, ids),
            "ceiling": None if ceiling_solved is None else coverage(first_successes(ceiling_solved), tries, ids),
            "policy_action_std": 0.2, "fit_report": None}  # fmt: skip


def eval_set(p3_pass1=None, p3_solved=None) -> dict:
    """Reported-phase units on the four declared tasks, seeds 0-4: BC pass@1 0.5 + 0.02 seed, 8/20 solved within 16
    (12/20 with the uniform noise); the sigma-BC methods as BC; P3 at BC's pass@1 (+- 0.02) and 14/20 solved
    unless ``p3_pass1`` / ``p3_solved`` (task -> its P3 pass@1 offset / solved count) say otherwise.
    Returns ``by`` as :func:`report` builds it: (task, cell, split) -> method -> seed -> result."""
    jitter = [0.01, -0.01, 0.0, 0.02, -0.02]
    by = {}
    for task, cell in pc.REPORTED_TASKS.items():
        rows = by.setdefault((task, cell, "eval"), {})
        for seed in range(5):
            bc = 0.5 + 0.02 * seed
            p3 = bc + (p3_pass1 or {}).get(task, jitter[seed])
            for name, p1, solved in (("bc", bc, 8), ("sigma_bc", bc, 8), ("sigma_matched", bc, 8),
                                     ("P3", p3, (p3_solved or {}).get(task, 14))):  # fmt: skip
                rows.setdefault(name, {})[seed] = result(task, cell, name, seed, "eval", p1, solved, solved + 4)
    return by


def write(by: dict) -> None:
    for (task, cell, split), rows in by.items():
        for name, seeds in rows.items():
            for seed, r in seeds.items():
                atomic_write_json(pc.result_path(task, cell, name, seed, split), r)


@pytest.fixture
def out(tmp_path, monkeypatch):
    monkeypatch.setattr(pc, "OUT", tmp_path)
    return tmp_path


def test_hierarchical_bootstrap_point_and_intervals():
    clear = np.zeros((5, CONFIGS))
    for s in range(5):
        clear[s, : 2 * (s + 1)] = 1  # 2, 4, ..., 10 of 20: mean 0.3
    point, lo, hi = pc.hierarchical_paired_bootstrap(clear)
    assert point == pytest.approx(0.3)
    assert 0 < lo < point < hi
    null = np.zeros((5, CONFIGS))
    null[:, :5], null[:, 5:10] = 1, -1
    point, lo, hi = pc.hierarchical_paired_bootstrap(null)
    assert point == pytest.approx(0.0)
    assert lo < 0 < hi
    assert np.isnan(pc.hierarchical_paired_bootstrap(clear[:1])[1:]).all()  # one seed: no interval
    assert pc.hierarchical_paired_bootstrap(clear) == pc.hierarchical_paired_bootstrap(clear)  # seeded


def test_hierarchical_bootstrap_resamples_both_levels():
    same_seeds = np.tile(np.r_[np.ones(6), np.zeros(14)], (5, 1))  # every seed alike: only configurations vary
    _, lo, hi = pc.hierarchical_paired_bootstrap(same_seeds)
    assert hi - lo > 0.1
    same_configs = np.repeat([[0.0], [0.2], [0.4], [0.6], [0.8]], CONFIGS, axis=1)  # only the seeds vary
    _, lo, hi = pc.hierarchical_paired_bootstrap(same_configs)
    assert hi - lo > 0.1


def test_docstring_example():
    (test,) = doctest.DocTestFinder().find(pc.hierarchical_paired_bootstrap, globs=vars(pc))
    assert doctest.DocTestRunner().run(test) == (0, 3)  # (failed, attempted)


def test_report_passes_on_data_built_to_pass(out, capsys):
    write(eval_set())
    summary = pc.report(None)
    rep = summary["reported"]
    line = rep["lines"]["push-v3 d5_n0.3 P3"]
    assert line["own@16-bc"]["mean"] == pytest.approx(0.3)
    assert line["own@16-bc"]["seeds"] == [0, 1, 2, 3, 4] and line["own@16-bc"]["configs"] == CONFIGS
    assert line["own@16-bc"]["ci"][0] > 0
    assert line["ceiling@16-bc"]["mean"] == pytest.approx(0.3)
    assert line["pass@1-bc"]["mean"] == pytest.approx(0.0)
    p3 = rep["verdicts"]["P3"]
    assert p3["pass@1"]["met"] and p3["coverage"]["met"] and p3["met"] and p3["pending"] == []
    assert len(p3["coverage"]["passed"]) == 4
    sigma = rep["verdicts"]["sigma_bc"]  # BC's coverage: the coverage target fails
    assert sigma["role"] == "secondary" and sigma["pass@1"]["met"] and not sigma["coverage"]["met"]
    printed = capsys.readouterr().out
    assert "solved within 16 tries" in printed and "not the unbiased pass@k estimator" in printed
    assert "P3 (primary)" in printed and "(5 seeds x 20 configs)" in printed
    assert rep["plot"] == "reported_solved_within.png"
    assert (out / rep["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "summary.json").read_text())["reported"]["verdicts"]["P3"]["met"]
    assert "selection" in summary and "push-v3 d5_n0.3 eval P3" in summary  # the per-method lines stay


def test_verdict_fails_on_data_built_to_fail(out, capsys):
    # pass@1 - BC: -0.03 on push-v3 (at the bound: passes), -0.05 on pick-place-v3 (the mean fails, the lower
    # bound does not), -0.1 on Lift (both fail); own@16: BC's on all but Lift
    p3_pass1 = {"push-v3": -0.03, "pick-place-v3": -0.05, "robosuite/lift": -0.1}
    by = eval_set(p3_pass1=p3_pass1, p3_solved={"push-v3": 8, "pick-place-v3": 8, "robosuite/can": 8})
    rep = pc.reported(by)
    p3 = rep["verdicts"]["P3"]
    assert rep["lines"]["robosuite/lift d5_n0.1 P3"]["pass@1-bc"]["mean"] == pytest.approx(-0.1)
    assert rep["lines"]["pick-place-v3 d5_n0.1 P3"]["pass@1-bc"]["ci"][0] > pc.PASS1_LOWER
    assert not p3["pass@1"]["met"] and p3["pass@1"]["failed"] == ["pick-place-v3", "robosuite/lift"]
    assert not p3["coverage"]["met"] and p3["coverage"]["passed"] == ["robosuite/lift"]
    assert not p3["met"]
    pc.print_reported(rep)
    assert "P3 (primary): pass@1 target" in (printed := capsys.readouterr().out)
    assert "NOT met: pick-place-v3, robosuite/lift" in printed and "both: NOT MET" in printed


def test_incomplete_seeds_do_not_count(out):
    by = eval_set()
    del by[("robosuite/can", "d10_n0.1", "eval")]["bc"][3]  # seed 3 of Can: P3 without its BC
    for name in ("P3", "sigma_bc", "sigma_matched"):
        del by[("robosuite/can", "d10_n0.1", "eval")][name][4]  # seed 4: BC without the others
    line = pc.reported(by)["lines"]["robosuite/can d10_n0.1 P3"]
    assert line["pass@1-bc"]["seeds"] == line["own@16-bc"]["seeds"] == [0, 1, 2]
    one = copy.deepcopy(by)
    for seed in (1, 2):
        del one[("robosuite/can", "d10_n0.1", "eval")]["P3"][seed]  # one paired seed: a mean, no interval
    rep = pc.reported(one)
    line = rep["lines"]["robosuite/can d10_n0.1 P3"]
    assert line["own@16-bc"]["mean"] == pytest.approx(0.3) and line["pass@1-bc"]["seeds"] == [0]
    assert line["pass@1-bc"]["ci"] is None and line["own@16-bc"]["ci"] is None
    assert "robosuite/can" in rep["verdicts"]["P3"]["pass@1"]["failed"]  # a mean alone passes no target
    assert "robosuite/can" not in rep["verdicts"]["P3"]["coverage"]["passed"]
    json.dumps(rep, allow_nan=False)  # strict JSON: no NaN for the missing interval
    assert pc.interval_text(None) == "no interval" and pc.interval_text([-0.1, 0.25]) == "[-0.100, +0.250]"
    del by[("robosuite/can", "d10_n0.1", "eval")]["P3"]  # no P3 on Can: its line is empty, its targets fail there
    rep = pc.reported(by)
    assert rep["lines"]["robosuite/can d10_n0.1 P3"]["pass@1-bc"] is None
    assert rep["verdicts"]["P3"]["pass@1"]["failed"] == ["robosuite/can"]
    assert rep["verdicts"]["P3"]["pending"] == ["robosuite/can"]  # 3 of 5 seeds, then none: provisional
    assert rep["verdicts"]["sigma_bc"]["pending"] == ["robosuite/can"]


def test_configurations_paired_by_id(out):
    by = eval_set()
    rows = by[("push-v3", "d5_n0.3", "eval")]
    p3 = rows["P3"][0]
    order = np.random.default_rng(0).permutation(CONFIGS)  # the same configurations in another order
    for kind in ("own", "ceiling"):
        p3[kind]["config_ids"] = [p3[kind]["config_ids"][i] for i in order]
        p3[kind]["first_success"] = [p3[kind]["first_success"][i] for i in order]
    seeds, d = pc.config_differences(rows, "bc", "P3", "own")
    assert seeds == [0, 1, 2, 3, 4] and d.shape == (5, CONFIGS)
    assert (d[0] == np.r_[np.zeros(8), np.ones(6), np.zeros(6)]).all()


def test_mismatched_config_ids_raise(out):
    by = eval_set()
    by[("push-v3", "d5_n0.3", "eval")]["P3"][2]["own"]["config_ids"] = [i + 1 for i in IDS]
    with pytest.raises(ValueError, match=r"push-v3_d5_n0.3_P3_seed2_eval.json and .*push-v3_d5_n0.3_bc_seed2_eval"):
        pc.reported(by)


def test_tuning_selection_unchanged(out, capsys):
    """The tuning phase (split "finetune"): the selection rule's choice, and no reported-phase entry."""
    # own@16 - BC: P1 +0.4 but pass@1 -0.1 (outside the bound), P3 +0.2, P4 +0.15 (outside the tie) at BC's pass@1
    spec = {"bc": (0.5, 8), "P1": (0.4, 16), "P3": (0.48, 12), "P4": (0.5, 11), "P5": (0.5, 18)}
    for task, cell in (("push-v3", "d5_n0.3"), ("pick-place-v3", "d5_n0.1")):
        for seed in (100, 101):
            for name, (pass1, solved) in spec.items():
                if name == "P5" and seed == 101:  # P5 misses a (task, seed): not eligible
                    continue
                r = result(task, cell, name, seed, "finetune", pass1, solved, 12 if name == "bc" else None, tries=64)
                atomic_write_json(pc.result_path(task, cell, name, seed, "finetune"), r)
    summary = pc.report(None)
    sel = summary["selection"]
    assert sel["cells"] == 4 and sel["eligible"] == ["P3", "P4"] and sel["chosen"] == "P3"
    assert sel["variants"]["P1"]["pass@1-bc"] == pytest.approx(-0.1) and not sel["variants"]["P1"]["within_bound"]
    assert sel["variants"]["P3"]["own@16-bc"] == pytest.approx(0.2)
    assert "reported" not in summary and not (out / "reported_solved_within.png").exists()
    by = {}  # P4 at P3's own@16: a tie (within 0.02 of the top) goes to the better pass@1
    for p in sorted(out.glob("*_finetune.json")):
        r = json.loads(p.read_text())
        if r["method"] == "P4":
            r["own"] = coverage(first_successes(12), 64)
        by.setdefault((r["task"], r["cell"], r["split"]), {}).setdefault(r["method"], {})[r["seed"]] = r
    assert pc.select(by)["chosen"] == "P4"
