"""`make demo` at smoke-test size: every stage runs and writes its outputs; its tables say what they measured."""

import json

import pytest

from recipes import demo


@pytest.mark.learning
def test_demo_quick_runs_end_to_end(tmp_path, capsys):
    demo.main(["--quick", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "robotics/fetch-pick-place" in printed and "metaworld/push-v3" in printed
    result = json.loads((tmp_path / "chain.json").read_text())
    assert set(result["arms"]) == {"bc", "postbc"}
    for arm in result["arms"].values():
        assert arm["curve"][0]["env_steps"] == 0 and arm["curve"][-1]["env_steps"] >= 60  # the budget was spent
        assert sorted(arm["solved_within"], key=int) == ["1", "2"]  # --quick: 2 tries per configuration
    for method in ("bc", "postbc"):
        assert result["controls"][method]["updates"] == result["arms"][method]["updates"]
        assert f"control: {method} + the same" in printed
    assert "finetuning rise" in printed
    assert "source: studies/results/sample_efficiency/main_pooled.json (written in commit" in printed
    assert (tmp_path / "demos" / "robotics_fetch-pick-place" / "header.json").exists()
    assert (tmp_path / "chain" / "checkpoints" / "postbc_seed0.pt").exists()


def _arm(method: str, before: float, after: float) -> dict:
    curve = [{"env_steps": 0, "success_rate": before, "success_ci": [0.0, 1.0]},
             {"env_steps": 6000, "success_rate": after, "success_ci": [0.0, 1.0]}]  # fmt: skip
    return {"method": method, "curve": curve, "solved_within": {"1": 0.1, "16": 0.5}}


@pytest.mark.parametrize("after, verdict", [(0.35, "met"), (0.34, "NOT met")])  # 0.35 - 0.25 is 0.0999... in floats
def test_chain_table_names_the_largest_rise_and_whether_the_target_holds(after, verdict):
    result = {"arms": {"bc": _arm("bc", 0.5, 0.45), "postbc": _arm("postbc", 0.25, after)},
              "controls": {"postbc": {"updates": 4000, "success_rate": 0.3, "success_ci": [0.2, 0.4]}}}  # fmt: skip
    table = demo.format_chain(result, 100)
    assert f"finetuning rise (postbc): {after - 0.25:+.2f} on 100 held-out episodes" in table
    assert table.endswith(f"(the demo's target: >= +0.10: {verdict})")
    assert "control: postbc + the same 4000 clean BC updates" in table and "0.50 [0.00, 1.00]" in table


def test_headline_reads_the_committed_study_with_its_seeds():
    text = demo.headline()
    assert "push-v3/d5_n0.3: seeds 0, 1, 2, 3, 4" in text and "pick-place-v3/d5_n0.1: seeds 0, 1, 2, 3, 4" in text
    assert "AUC ratio vs BC [95% CI]" in text and "\ndsrl:" in text and "\nbest_of_n:" in text
