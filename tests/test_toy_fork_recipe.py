"""Smoke test of ``recipes/toy_fork.py``: every family trains, is evaluated and plotted, with tiny budgets.

It checks the plumbing (files written, metrics well formed, the expert's reference row, resume), not
the story: 20 updates of tiny nets say nothing about multimodality (the full run does, see
``recipes/results/toy_fork.json``).
"""

from __future__ import annotations

import json

import pytest

from postbc.toys import fork_study

TINY = [
    "--demos", "8", "--steps", "20", "--token-steps", "20", "--batch-size", "32", "--horizon", "4",
    "--action-steps", "2",
    "--width", "32", "--num-blocks", "1", "--tf-width", "16", "--tf-depth", "1", "--bet-bins", "4",
    "--bet-history", "2", "--token-bins", "8", "--ddim-steps", "2", "--flow-steps", "2",
    "--eval-episodes", "3", "--fork-samples", "10", "--plot-trajectories", "2", "--workers", "1", "--no-progress",
]  # fmt: skip


@pytest.fixture(scope="module")
def recipe():
    from recipes import toy_fork

    return toy_fork


@pytest.fixture(scope="module")
def run(recipe, tmp_path_factory):
    out = tmp_path_factory.mktemp("toy_fork")
    return recipe.main([*TINY, "--out", str(out)]), out


def test_writes_results_and_plots(run, recipe):
    summary, out = run
    for name in ("toy_fork.json", "toy_fork_histogram.png", "toy_fork_trajectories.png"):
        assert (out / name).stat().st_size > 0, name
    on_disk = json.loads((out / "toy_fork.json").read_text())
    assert [r["family"] for r in on_disk["table"]] == ["expert", *fork_study.FAMILIES]
    assert "paths" not in on_disk["results"]["diffusion"]["eval"]  # the raw paths stay in <family>.json


def test_metrics_are_well_formed(run, recipe):
    summary, out = run
    for row in summary["table"]:
        assert abs(row["fork_left"] + row["fork_average"] + row["fork_right"] - 1) < 1e-6, row
        assert abs(row["success"] + row["collision"] + row["timeout"] - 1) < 1e-6, row
        lo, hi = row["success_ci"]
        assert 0 <= lo <= row["success"] <= hi <= 1, row
    for name in fork_study.FAMILIES:
        result = json.loads((out / f"{name}.json").read_text())
        assert result["fork"]["samples"] == len(result["fork"]["a_x"]) == 10
        assert result["eval"]["episodes"] == 3 and len(result["eval"]["paths"]) == 2


def test_expert_row_is_the_reference(run):
    summary, _ = run
    expert = summary["table"][0]
    assert expert["success"] == 1.0 and expert["collision"] == 0.0
    assert expert["fork_average"] == 0.0  # the demonstrated actions at F are (-1, 1) or (1, 1)


def test_finished_families_are_not_retrained(run, recipe):
    _, out = run
    before = {n: (out / f"{n}.json").stat().st_mtime_ns for n in fork_study.FAMILIES}
    recipe.main([*TINY, "--out", str(out)])
    assert {n: (out / f"{n}.json").stat().st_mtime_ns for n in fork_study.FAMILIES} == before


def test_help(recipe, capsys):
    with pytest.raises(SystemExit):
        recipe.parse_args(["--help"])
    assert "--action-steps" in capsys.readouterr().out


class _RecordingChunkPolicy:
    """A chunk "policy" whose k-th action is (X[k], 0): the path shows which chunk entries were executed."""

    X = (1.0, -0.5, 0.25, 0.0)

    def __new__(cls, horizon=4):
        import torch
        from tensordict.nn import TensorDictModuleBase

        class Policy(TensorDictModuleBase):
            in_keys, out_keys = ["observation"], ["action"]

            def __init__(self):
                super().__init__()
                self.horizon, self.seen = horizon, []

            def forward(self, td):
                self.seen.append(td["observation"].clone())
                chunk = torch.zeros(*td.batch_size, self.horizon, 2)
                chunk[..., 0] = torch.tensor(cls.X[: self.horizon])
                return td.set("action", chunk)

        return Policy()


@pytest.mark.parametrize("history", [1, 2])
def test_closed_loop_executes_receding_horizon_and_feeds_the_history(history):
    """Two of every four actions, then a new query (the path's x steps alternate 1, -0.5 times STEP), with
    the observation history padded at the start by the first observation, newest frame last."""
    import torch

    from postbc.envs import fork as F

    args = fork_study.parse_args([*TINY, "--eval-episodes", "2", "--plot-trajectories", "2"])
    policy = _RecordingChunkPolicy()
    out = fork_study.closed_loop(policy, args, obs_history=history, desc="test")
    for episode in out["paths"]:
        xy = torch.tensor(episode["xy"])  # (T+1, 2)
        assert xy.shape == (F.MAX_STEPS + 1, 2)  # never reaches the goal: truncated at 80 steps
        dx = (xy[1:, 0] - xy[:-1, 0]) / F.STEP
        torch.testing.assert_close(dx, torch.tensor([1.0, -0.5] * (F.MAX_STEPS // 2)), atol=0.03, rtol=0)
    queries = policy.seen[1:]  # the first call is evaluate's shape probe
    assert len(queries) == 2 * F.MAX_STEPS // 2  # one query every 2 steps, 2 episodes
    if history > 1:
        first, second = queries[0].squeeze(0), queries[1].squeeze(0)  # (To, D)
        path = torch.tensor(out["paths"][0]["xy"])
        torch.testing.assert_close(first, path[0].expand(2, 2), atol=1e-3, rtol=0)  # padded by the start
        torch.testing.assert_close(second, path[1:3], atol=1e-3, rtol=0)  # the frames at t = 1, 2
    else:
        assert queries[0].shape[-1] == 2 and queries[0].ndim <= 2
