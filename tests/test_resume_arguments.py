"""A resume continues the run it was written by, or refuses, naming what changed (pretraining, finetuning, studies)."""

from __future__ import annotations

import logging

import pytest

from postbc.distributed import Run, run_study
from postbc.train import pretrain
from postbc.train.checkpoint import load_checkpoint, save_checkpoint
from tests.test_driver import Recording, _run
from tests.test_pretrain import KW, make_run


def test_pretrain_refuses_a_resume_with_another_schedule_or_step_count(tmp_path):
    ckpt = tmp_path / "c.pt"
    _, loss, buffer = make_run(0)
    pretrain(loss, buffer, checkpoint=ckpt, stop_after=15, **KW)  # lr 1e-3, 30 steps, stopped at 15
    for change, named in [({"lr": 1e-2}, "lr: 0.001 -> 0.01"), ({"steps": 10}, "steps: 30 -> 10"),
                          ({"warmup_steps": 2}, "warmup_steps: 5 -> 2")]:  # fmt: skip
        _, loss, buffer = make_run(0)
        with pytest.raises(ValueError, match=f"c.pt was written by a run with other settings.*{named}"):
            pretrain(loss, buffer, checkpoint=ckpt, **{**KW, **change})
    _, loss, buffer = make_run(0)
    assert pretrain(loss, buffer, checkpoint=ckpt, **KW)["resumed_from"] == 15  # the same settings resume


def test_pretrain_resumes_an_older_checkpoint_without_settings_with_a_warning(tmp_path, caplog):
    ckpt = tmp_path / "c.pt"
    _, loss, buffer = make_run(0)
    pretrain(loss, buffer, checkpoint=ckpt, stop_after=15, **KW)
    old = load_checkpoint(ckpt)
    save_checkpoint({k: v for k, v in old.items() if k != "run"}, ckpt)
    _, loss, buffer = make_run(0)
    with caplog.at_level(logging.WARNING):
        assert pretrain(loss, buffer, checkpoint=ckpt, **KW)["resumed_from"] == 15
    assert "records no settings" in caplog.text


def test_finetuning_refuses_another_schedule_and_a_shorter_budget_but_may_extend(tmp_path):
    ckpt = tmp_path / "f.pt"
    _run(Recording(), total_steps=48, eval_every=12, checkpoint=ckpt, stop_after=24)
    with pytest.raises(ValueError, match="other settings.*eval_every: 12 -> 6"):
        _run(Recording(), total_steps=48, eval_every=6, checkpoint=ckpt)
    with pytest.raises(ValueError, match="other settings.*eval_episodes: 5 -> 3"):
        _run(Recording(), total_steps=48, eval_every=12, eval_episodes=3, checkpoint=ckpt)
    with pytest.raises(ValueError, match="48 env steps, resumed with total_steps=36.*never shortens"):
        _run(Recording(), total_steps=36, eval_every=12, checkpoint=ckpt)
    out = _run(Recording(), total_steps=60, eval_every=12, checkpoint=ckpt)  # extended: 60 > 48
    assert out["resumed_from"] == 24 and out["env_steps"] >= 60


class _Tuned(Recording):
    def __init__(self, utd):
        super().__init__()
        self.utd = utd

    def settings(self):
        return {"utd_ratio": self.utd}


def test_finetuning_refuses_other_algorithm_settings(tmp_path):
    ckpt = tmp_path / "f.pt"
    _run(_Tuned(0.3), total_steps=48, eval_every=12, checkpoint=ckpt, stop_after=24)
    with pytest.raises(ValueError, match="finetuner: {'utd_ratio': 0.3} -> {'utd_ratio': 0.6}"):
        _run(_Tuned(0.6), total_steps=48, eval_every=12, checkpoint=ckpt)


def square(x: int) -> dict:
    return {"y": x * x}


def test_a_study_refuses_a_result_written_with_other_arguments_and_names_an_unreadable_one(tmp_path):
    run_study([Run("a", square, {"x": 3})], tmp_path, progress=False)
    with pytest.raises(ValueError, match=r"a.json was written by another run under the key 'a' \(x: 3 -> 4\)"):
        run_study([Run("a", square, {"x": 4})], tmp_path, progress=False)
    assert run_study([Run("a", square, {"x": 3})], tmp_path, progress=False)["a"]["y"] == 9
    (tmp_path / "b.json").write_text("")  # a 0-byte result (a disk that filled up)
    with pytest.raises(ValueError, match=r"b.json: not a readable result \(0 bytes"):
        run_study([Run("b", square, {"x": 2})], tmp_path, progress=False)
