"""The finetuning driver: budget in executed env steps, one schedule, pending-batch checkpoints, exact resume."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy

from postbc.envs.bandit import ContextualBandit
from postbc.train.checkpoint import load_checkpoint, save_checkpoint
from postbc.train.driver import Finetuner, run_finetuning
from postbc.train.schedule import FinetuneSchedule


class Recording(Finetuner):
    """Batches of ``rows`` chunk transitions of ``steps`` env steps each; every training episode succeeds.

    Its "model" is a running sum of random draws (the global RNG) over the batch ids it trained on, so an
    exact resume must restore both the RNG and the pending batch.
    """

    def __init__(self, rows=4, steps=3):
        self.rows, self.steps = rows, steps
        self.collected, self.trained, self.pretrained_calls = 0, [], []
        self.total = torch.zeros(())

    def collect(self):
        self.collected += 1
        n = self.rows
        return TensorDict({"batch_id": torch.full((n,), self.collected),
                           ("next", "executed_steps"): torch.full((n, 1), self.steps),
                           ("next", "done"): torch.ones(n, 1, dtype=torch.bool),
                           ("next", "success"): torch.ones(n, 1, dtype=torch.bool)}, batch_size=[n])  # fmt: skip

    def train(self, batch, env_steps):
        self.trained.append(int(batch["batch_id"][0]))
        self.total = self.total + torch.rand(()) * int(batch["batch_id"][0])
        return {"updates": 2, "loss": float(self.total)}

    def evaluation_policy(self, pretrained):
        self.pretrained_calls.append(pretrained)
        return RandomPolicy(ContextualBandit().action_spec)

    def state_dict(self):
        return {"collected": self.collected, "trained": list(self.trained), "total": self.total.clone()}

    def load_state_dict(self, state):
        self.collected, self.trained, self.total = state["collected"], list(state["trained"]), state["total"].clone()


_BANDIT = object()  # _run's default eval env: a fresh ContextualBandit(seed=3)


def _run(finetuner, eval_env=_BANDIT, logger=None, **schedule):
    """``run_finetuning`` on ``FinetuneSchedule(**schedule)`` (5 evaluation episodes, no bar, unless given)."""
    schedule = FinetuneSchedule(**{"eval_episodes": 5, "progress": False, **schedule})
    eval_env = ContextualBandit(seed=3) if eval_env is _BANDIT else eval_env
    return run_finetuning(finetuner, schedule, eval_env=eval_env, logger=logger)


def test_budget_counts_executed_steps_and_the_schedule_is_shared():
    ft = Recording(rows=4, steps=3)  # 12 env steps per batch (4 decisions)
    out = _run(ft, total_steps=50, eval_every=20)
    assert out["env_steps"] == 60 and out["iterations"] == 5 and out["updates"] == 10
    assert [p["env_steps"] for p in out["curve"]] == [0, 24, 48, 60]  # first batch past 20, 40, then the end
    assert ft.pretrained_calls == [True, False, False, False]
    # the training episodes all succeeded; the evaluation's own rate is not overwritten by them
    assert all(p["train_success_rate"] == 1.0 for p in out["curve"][1:])
    assert all(p["success_rate"] == sum(p["successes"]) / 5 for p in out["curve"])
    assert out["history"][-1]["env_steps"] == 60 and "train/loss" in out["history"][-1]


class Silent(Recording):
    """Every other batch runs no update (a warm-up): its statistics must not enter the means."""

    def train(self, batch, env_steps):
        idle = int(batch["batch_id"][0]) % 2 == 1
        return {"updates": 0, "loss": 0.0} if idle else {"updates": 2, "loss": 5.0}


def test_batches_without_updates_add_no_statistics():
    out = _run(Silent(), total_steps=48, eval_env=None)
    assert out["updates"] == 4 and out["history"][-1]["train/loss"] == 5.0


class Counting(Recording):
    """Batch k reports loss k, so a point's mean tells which batches it averaged."""

    def train(self, batch, env_steps):
        return {"updates": 1, "loss": float(batch["batch_id"][0])}


def test_a_point_averages_every_batch_since_the_last_point_even_after_a_log():
    # 12 env steps per batch; logs every 12 steps, points every 36: each log empties the log window first
    out = _run(Counting(), total_steps=72, eval_every=36, log_every=12)
    assert [p["env_steps"] for p in out["curve"]] == [0, 36, 72]
    assert [p["loss"] for p in out["curve"][1:]] == [2.0, 5.0]  # means of batches 1-3 and 4-6
    assert [h["train/loss"] for h in out["history"]] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


class Diverging(Recording):
    """The third batch's update diverges."""

    def train(self, batch, env_steps):
        super().train(batch, env_steps)
        return {"updates": 2, "loss_actor": float("nan") if int(batch["batch_id"][0]) == 3 else 1.0}


def test_a_non_finite_loss_stops_the_run_and_the_last_checkpoint_is_the_state_before_it(tmp_path):
    path = tmp_path / "ft.pt"
    with pytest.raises(FloatingPointError, match=r"loss_actor.*env step 36 \(after 4 updates\).*ft\.pt keeps"):
        _run(Diverging(), total_steps=72, eval_every=12, checkpoint=path)
    saved = torch.load(path, weights_only=True)
    assert saved["driver"]["env_steps"] == 36 and saved["finetuner"]["trained"] == [1, 2]  # batch 3 pending


def test_stop_and_resume_train_the_pending_batch_and_match_the_uninterrupted_run(tmp_path):
    torch.manual_seed(0)
    full = Recording()
    ref = _run(full, total_steps=48, eval_every=24)
    path = tmp_path / "ft.pt"
    torch.manual_seed(0)
    first = Recording()
    part = _run(first, total_steps=48, eval_every=24, checkpoint=path, stop_after=30)
    assert part["stopped"] and part["env_steps"] == 36 and first.trained == [1, 2]  # batch 3 is pending
    torch.manual_seed(123)  # another RNG state: the checkpoint's must win
    second = Recording()
    rest = _run(second, total_steps=48, eval_every=24, checkpoint=path)
    assert rest["resumed_from"] == 36 and not rest["stopped"]
    assert second.trained == [1, 2, 3, 4] == full.trained
    assert torch.equal(second.total, full.total)
    assert [p["env_steps"] for p in rest["curve"]] == [p["env_steps"] for p in ref["curve"]]
    again = _run(Recording(), total_steps=48, eval_every=24, checkpoint=path)  # a finished run returns at once
    assert again["env_steps"] == 48 and again["iterations"] == 4 and len(again["curve"]) == len(ref["curve"])


def test_stop_after_at_or_past_the_budget_is_ignored():
    out = _run(Recording(), total_steps=24, stop_after=24)
    assert not out["stopped"] and out["env_steps"] == 24


def test_foreign_checkpoint_and_bad_arguments_are_refused(tmp_path):
    path = tmp_path / "old.pt"
    save_checkpoint({"counters": {"env_steps": 3}}, path)  # another loop's layout
    with pytest.raises(ValueError, match="old.pt.*not a finetuning checkpoint"):
        _run(Recording(), total_steps=12, checkpoint=path)
    # a checkpoint of the first format predates the chunk-reward fix: its buffer holds wrong transitions
    path = tmp_path / "pre_fix.pt"
    torch.manual_seed(0)
    _run(Recording(), total_steps=48, eval_every=24, checkpoint=path, stop_after=30)
    ckpt = load_checkpoint(path)
    save_checkpoint({**ckpt, "format": "postbc-finetune-1"}, path)
    with pytest.raises(ValueError, match="pre_fix.pt.*before the chunk-reward fix.*cannot resume"):
        _run(Recording(), total_steps=48, eval_every=24, checkpoint=path)
    with pytest.raises(ValueError, match="total_steps"):
        _run(Recording(), total_steps=0)
    with pytest.raises(ValueError, match="eval_every"):
        _run(Recording(), total_steps=12, eval_every=0)


def test_evaluations_draw_from_their_own_seed_and_leave_the_training_stream_alone():
    """A point's draws depend on eval_seed only (not on what ran before), and training never sees them."""
    runs = []
    for global_seed, episodes in [(0, 5), (1, 5), (0, 1)]:
        torch.manual_seed(global_seed)
        finetuner = Recording()
        out = _run(finetuner, total_steps=24, eval_every=12, eval_seed=7, eval_episodes=episodes)
        runs.append((out["curve"], finetuner.total))
    (curve_a, total_a), (curve_b, _), (_, total_c) = runs
    assert [p["mean_return"] for p in curve_a] == [p["mean_return"] for p in curve_b]  # another global seed
    assert len({p["mean_return"] for p in curve_a}) == 1  # every point: the same draws on the same configs
    assert torch.equal(total_a, total_c)  # fewer evaluation draws, the same training


class _ModeRecorder(torch.nn.Module):
    """A random bandit policy that records the exploration type it was called under."""

    def __init__(self):
        super().__init__()
        self.modes, self.random = [], RandomPolicy(ContextualBandit().action_spec)

    def forward(self, td):
        from torchrl.envs.utils import exploration_type

        self.modes.append(exploration_type())
        return self.random(td)


def test_the_other_actor_is_evaluated_beside_the_curve_on_the_same_first_episodes():
    """other_actor_episodes: every point after the first also reports the sampled actor, on the first N of the
    same configurations, and the training stream is the one of a run without it."""
    from torchrl.envs.utils import ExplorationType

    totals, curves, modes = [], [], []
    for other in (0, 3):
        torch.manual_seed(0)
        finetuner, recorder = Recording(), _ModeRecorder()
        finetuner.evaluation_policy = lambda pretrained, r=recorder: r
        out = _run(finetuner, total_steps=24, eval_every=12, eval_seed=7, other_actor_episodes=other)
        totals.append(finetuner.total)
        curves.append(out["curve"])
        modes.append(recorder.modes)
    plain, both = curves
    assert torch.equal(totals[0], totals[1])
    assert all("other_actor" not in p for p in plain) and "other_actor" not in both[0]
    assert len(both) == 3
    for p in both[1:]:
        o = p["other_actor"]
        assert o["exploration"] == ExplorationType.RANDOM.value and o["num_episodes"] == 3
        assert len(o["successes"]) == 3 and o["config_ids"] == p["config_ids"][:3]
    # the curve's own points are unchanged by the extra evaluations
    assert [p["mean_return"] for p in plain] == [p["mean_return"] for p in both]
    # the extra episodes ran sampled, and only they: the deterministic calls are the same in both runs
    (plain_modes, both_modes) = modes
    R, D = ExplorationType.RANDOM, ExplorationType.DETERMINISTIC
    assert both_modes.count(D) == plain_modes.count(D) > 0
    assert both_modes.count(R) - plain_modes.count(R) >= 2 * 3  # two points x 3 episodes, each >= 1 policy call
    with pytest.raises(ValueError, match="other_actor_episodes"):
        _run(Recording(), total_steps=12, other_actor_episodes=-1)
