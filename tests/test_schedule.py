"""The finetuning schedule: one object that every finetuner and the driver take, checked once; old keywords warn."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import IQLLoss

from postbc.envs.bandit import ContextualBandit
from postbc.losses import DiffusionLoss
from postbc.losses.dppo import DPPOLoss
from postbc.losses.dsrl import make_chunk_sac, make_dsrl_na, make_dsrl_sac
from postbc.modules import DiffusionPolicy
from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble
from postbc.modules.dppo import DiffusionChainActor
from postbc.train import (
    FinetuneSchedule,
    finetune_best_of_n,
    finetune_dppo,
    finetune_dsrl,
    finetune_filtered_bc,
    run_finetuning,
)
from postbc.transforms import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction
from tests.test_driver import Recording


def _dsrl(method: str):
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1, num_inference_steps=2)

    def make(configs, seed):
        env = TransformedEnv(ContextualBandit(max_steps=4, configs=configs, seed=seed), ExecuteChunk(2))
        return env if method == "sac" else env.append_transform(NoiseToAction(policy))

    env, eval_env = make(None, 0), make(range(100, 110), 1)
    if method == "dsrl_sac":
        actor, _, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    elif method == "dsrl_na":
        actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    else:
        actor, _, loss = make_chunk_sac(env, hidden=16, num_layers=1)
    return lambda **kw: finetune_dsrl(env, eval_env, actor, loss, warmup_steps=8, batch_size=8, **kw)


def _best_of_n():
    policy = DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2)
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    loss = IQLLoss(policy, q, v, num_qvalue_nets=2, expectile=0.7)
    actor = BestOfNActor(policy, LossQEnsemble(loss), num_samples=4)
    env = TransformedEnv(ContextualBandit(), ExecuteChunk(1, gamma=0.9))
    return lambda **kw: finetune_best_of_n(env, actor, loss, frames_per_batch=8, buffer_size=100, batch_size=8,
                                           gamma=0.9, prefit_updates=4, eval_env=ContextualBandit(seed=1),
                                           **kw)  # fmt: skip


def _dppo():
    env = TransformedEnv(ContextualBandit(), ExecuteChunk(1, gamma=0.9))
    actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2), finetune_steps=2)
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    return lambda **kw: finetune_dppo(env, DPPOLoss(actor, critic), frames_per_batch=8, gamma=0.9, minibatch_size=8,
                                      eval_env=ContextualBandit(seed=1), **kw)  # fmt: skip


def _filtered_bc():
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    env = ContextualBandit(radius=1.0, configs=range(1000, 2000))  # a wide disc: rounds with successes to keep
    return lambda **kw: finetune_filtered_bc(env, DiffusionLoss(policy), episodes_per_round=16, updates_per_round=3,
                                             batch_size=8, eval_env=ContextualBandit(configs=range(5000, 5100)),
                                             **kw)  # fmt: skip


FINETUNERS = {
    "dsrl_sac": lambda: _dsrl("dsrl_sac"),
    "dsrl_na": lambda: _dsrl("dsrl_na"),
    "sac": lambda: _dsrl("sac"),
    "best_of_n": _best_of_n,
    "dppo": _dppo,
    "filtered_bc": _filtered_bc,
}
_CURVE_KEYS = ("env_steps", "updates", "success_rate", "mean_return", "successes", "config_ids")


def _curve(out):
    return [{k: p[k] for k in _CURVE_KEYS} for p in out["curve"]]


@pytest.mark.parametrize("name", sorted(FINETUNERS))
def test_every_finetuner_takes_the_schedule_and_the_old_keywords_give_the_same_curve(name):
    """A schedule of 2 evaluation points; the deprecated keywords warn, naming schedule=, and run the same."""
    torch.manual_seed(0)
    schedule = FinetuneSchedule(total_steps=32, eval_points=2, eval_episodes=4, eval_seed=5, progress=False)
    new = FINETUNERS[name]()(schedule=schedule)
    torch.manual_seed(0)
    run = FINETUNERS[name]()
    with pytest.warns(DeprecationWarning, match="schedule="):
        old = run(total_steps=32, eval_every=16, eval_episodes=4, eval_seed=5, progress=False)
    assert [p["env_steps"] for p in new["curve"]][0] == 0 and len(new["curve"]) >= 3  # 0, the 16-step points, end
    assert new["env_steps"] >= 32 and new["updates"] > 0
    assert all(len(p["successes"]) == 4 for p in new["curve"])  # the schedule's eval_episodes, not a default
    assert _curve(new) == _curve(old)
    assert new["updates"] == old["updates"] and new["iterations"] == old["iterations"]


def test_the_driver_takes_the_schedule_and_warns_on_the_old_keywords():
    schedule = FinetuneSchedule(total_steps=36, eval_points=3, eval_episodes=3, progress=False)
    torch.manual_seed(0)
    new = run_finetuning(Recording(), schedule, eval_env=ContextualBandit(seed=3))
    torch.manual_seed(0)
    with pytest.warns(DeprecationWarning, match=r"run_finetuning: the keywords .*schedule=FinetuneSchedule"):
        old = run_finetuning(Recording(), total_steps=36, eval_every=12, eval_episodes=3, progress=False,
                             eval_env=ContextualBandit(seed=3))  # fmt: skip
    assert [p["env_steps"] for p in new["curve"]] == [0, 12, 24, 36]
    assert _curve(new) == _curve(old) and new["history"] == old["history"]


def test_the_schedule_alone_warns_nothing_and_mixing_both_forms_is_refused():
    schedule = FinetuneSchedule(total_steps=12, eval_episodes=2, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run_finetuning(Recording(), schedule, eval_env=ContextualBandit(seed=3))
    with pytest.raises(TypeError, match=r"schedule= and the schedule's keywords \['eval_every'\]"):
        run_finetuning(Recording(), schedule, eval_every=4)
    with pytest.raises(TypeError, match="missing schedule="):
        run_finetuning(Recording())
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['eval_everyy'\]"):
        run_finetuning(Recording(), schedule, eval_everyy=4)
    with pytest.raises(TypeError, match="schedule= takes a FinetuneSchedule, got dict"):
        run_finetuning(Recording(), {"total_steps": 12})


def test_the_defaults_are_the_drivers_and_the_intervals_follow_them():
    s = FinetuneSchedule(total_steps=100)
    assert (s.eval_every, s.eval_points, s.eval_episodes, s.eval_seed, s.other_actor_episodes) == (None, None, 20, 0, 0)
    assert (s.log_every, s.checkpoint, s.checkpoint_every, s.resume, s.stop_after, s.progress) == (
        1000, None, None, True, None, True)  # fmt: skip
    assert s.eval_interval is None and s.checkpoint_interval is None
    assert FinetuneSchedule(total_steps=100, eval_every=30).checkpoint_interval == 30
    assert FinetuneSchedule(total_steps=100, eval_points=3, checkpoint_every=1).checkpoint_interval == 1
    assert FinetuneSchedule(total_steps=5, eval_points=10).eval_interval == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.total_steps = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("field", "value", "need"),
    [
        ("total_steps", 0, "an integer >= 1"),
        ("total_steps", 2.5, "an integer >= 1"),
        ("total_steps", True, "an integer >= 1"),
        ("eval_every", 0, "an integer >= 1 or None"),
        ("eval_points", -1, "an integer >= 1 or None"),
        ("checkpoint_every", 0, "an integer >= 1 or None"),
        ("eval_episodes", 0, "an integer >= 1"),
        ("eval_seed", "0", "an integer"),
        ("other_actor_episodes", -1, "an integer >= 0"),
        ("log_every", 0, "an integer >= 1"),
        ("checkpoint", 3, "a path or None"),
        ("stop_after", -1, "an integer >= 0 or None"),
        ("resume", 1, "True or False"),
        ("progress", None, "True or False"),
    ],
)
def test_a_bad_field_is_named(field, value, need):
    settings = {"total_steps": 10, field: value}
    message = rf"^FinetuneSchedule\.{field}: need {need}, got {value!r}$".replace("+", r"\+")
    with pytest.raises(ValueError, match=message):
        FinetuneSchedule(**settings)


def test_eval_every_and_eval_points_are_one_setting():
    with pytest.raises(ValueError, match=r"FinetuneSchedule\.eval_every and eval_points: set one of them"):
        FinetuneSchedule(total_steps=10, eval_every=2, eval_points=5)
    with pytest.raises(ValueError, match=r"FinetuneSchedule\.eval_every"):
        FinetuneSchedule(total_steps=10).replace(eval_every=-3)
