"""Study v3's measures and report: steps to 0.75 held two points, the paired log-ratio interval, the table."""

import json
import math

import pytest

from studies import sample_efficiency_v3 as v3


def _result(arm: str, seed: int, successes: list[float], budget: int = 50_000) -> dict:
    step = budget // (len(successes) - 1)
    curve = [{"env_steps": i * step, "success_rate": s} for i, s in enumerate(successes)]
    return {"arm": arm, "seed": seed, "budget": budget, "curve": curve}


def test_measures_interpolate_the_held_crossing_and_censor_at_the_budget():
    m = v3.measures(_result("bc", 0, [0.5, 0.6, 0.8, 0.9, 0.7, 0.9]))  # holds from 20k: 10k + 10k * 0.15 / 0.2
    assert m["steps"] == pytest.approx(17_500) and m["final"] == pytest.approx(0.8)
    never = v3.measures(_result("bc", 1, [0.5, 0.8, 0.5, 0.8, 0.5, 0.8]))  # never two points in a row
    assert math.isinf(never["steps"])


def test_paired_log_ratio_is_a_t_interval_over_seeds_with_censored_runs_at_the_budget():
    base = {s: v3.measures(_result("bc", s, [0.5, 0.6, 0.7, 0.8, 0.9, 0.9])) for s in range(4)}  # ~27.5k each
    fast = {s: v3.measures(_result("postbc", s, [0.5, 0.8, 0.9, 0.9, 0.9, 0.9])) for s in range(4)}
    out = v3.paired_log_ratio(base, fast)
    assert out["seeds"] == [0, 1, 2, 3] and out["ratio"] < 1
    assert out["t_interval"][0] == pytest.approx(out["t_interval"][1])  # identical pairs: zero width
    censored = {s: v3.measures(_result("postbc", s, [0.1] * 6)) for s in range(4)}
    assert v3.paired_log_ratio(base, censored)["ratio"] == pytest.approx(50_000 / base[0]["steps"])
    mixed = {0: fast[0], 1: censored[1], 2: fast[2], 3: censored[3]}
    lo, hi = v3.paired_log_ratio(base, mixed)["t_interval"]
    assert lo < 0 < hi  # half faster, half censored: the interval spans 1x
    assert v3.paired_log_ratio(base, {0: fast[0]}) is None  # one pair has no interval


def test_report_reads_every_run_and_writes_the_table_and_the_plot(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(v3, "OUT", tmp_path)
    for s in range(3):
        (tmp_path / f"bc_seed{s}.json").write_text(json.dumps(_result("bc", s, [0.5, 0.6, 0.7, 0.8, 0.9, 0.9])))
        (tmp_path / f"postbc_seed{s}.json").write_text(json.dumps(_result("postbc", s, [0.4, 0.8, 0.9, 0.8, 0.9, 0.9])))
    summary = v3.main(["report"]) or json.loads((tmp_path / "summary.json").read_text())
    printed = capsys.readouterr().out
    assert "| postbc | 2 |" in printed and "censored" not in printed
    assert summary["primary"]["seeds"] == [0, 1, 2] and summary["primary"]["ratio"] < 1
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_an_arm_names_its_pretraining_method():
    assert v3.parse_arm("bc") == ("bc", ["pretrain.method=bc"])
    assert v3.parse_arm("pb:pretrain.method=postbc,posterior.beta=0.5")[1] == ["pretrain.method=postbc",
                                                                               "posterior.beta=0.5"]
    with pytest.raises(ValueError, match="pretrain.method"):
        v3.parse_arm("pb:posterior.beta=0.5")


def test_studies_compose_the_uncalibrated_postbc_and_their_arms_override_it():
    """The recipe's PostBC defaults are the calibrated variant's; the studies committed before keep the old ones."""
    from postbc.pipeline.schema import PosteriorConfig
    from studies.sample_efficiency import config

    recipe = PosteriorConfig()
    assert (recipe.stopping, recipe.num_members, recipe.beta) == ("oob", 64, 0.5)
    old = config("push-v3", []).posterior
    assert (old.stopping, old.num_members, old.beta) == ("steps", 16, 1.0)
    _, overrides = v3.parse_arm("postbc:pretrain.method=postbc,posterior.stopping=oob,posterior.num_members=64,"
                                "posterior.beta=0.5")  # fmt: skip
    arm = config("push-v3", overrides).posterior
    assert (arm.stopping, arm.num_members, arm.beta) == ("oob", 64, 0.5)
