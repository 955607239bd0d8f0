"""`make demo` at smoke-test size: every stage runs and writes its outputs."""

import json

import pytest

from recipes import demo


@pytest.mark.learning
def test_demo_quick_runs_end_to_end(tmp_path, capsys):
    demo.main(["--quick", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "metaworld/push-v3" in printed and "toy/fork" in printed
    assert "Best-of-16 with a learned IQL critic" in printed
    summary = json.loads((tmp_path / "coverage" / "results.json").read_text())
    assert summary["num_seeds"] == 1
    assert {"bc/sparse/success", "postbc/finetuned/sparse_auc"} <= set(summary["table"])
    assert (tmp_path / "coverage" / "coverage.png").stat().st_size > 0
    assert (tmp_path / "demos" / "toy_fork" / "header.json").exists()
