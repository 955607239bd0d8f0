"""The finetuners' one call convention (:mod:`postbc.train.call_forms`) and their old call forms.

Every entry point takes the env it collects in first and a ``FinetuneSchedule``; Best-of-N and DPPO build their
TorchRL ``Collector`` (and Best-of-N its replay buffer) themselves. The old forms (the caller's collector where the
env now goes; filtered BC's loss before its env) still run and warn, and a run in the old form and the same run
in the new form, from the same seeds, are the same run bit for bit: the same curve, updates, parameters and
replay data (what the recipe's stages rely on, now that they call the new form).
"""

from __future__ import annotations

import inspect
import warnings

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import IQLLoss

from postbc.data import offline_to_online_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.losses import DiffusionLoss
from postbc.losses.dppo import DPPOLoss
from postbc.modules import DiffusionPolicy
from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble
from postbc.modules.dppo import DiffusionChainActor
from postbc.train import FinetuneSchedule, finetune_best_of_n, finetune_dppo, finetune_dsrl, finetune_filtered_bc
from postbc.transforms import ExecuteChunk
from tests.test_best_of_n import _bandit_demo_transitions

FINETUNERS = [finetune_dsrl, finetune_best_of_n, finetune_dppo, finetune_filtered_bc]
P = inspect.Parameter


@pytest.mark.parametrize("finetuner", FINETUNERS, ids=lambda f: f.__name__)
def test_every_finetuner_takes_the_env_first_and_a_schedule(finetuner):
    params = inspect.signature(finetuner).parameters
    names = list(params)
    assert names[0] == "env" and params["env"].kind == P.POSITIONAL_OR_KEYWORD
    schedule = params["schedule"]
    assert schedule.kind == P.POSITIONAL_OR_KEYWORD and "FinetuneSchedule" in str(schedule.annotation)
    # the modules sit between the env and the schedule; everything after the schedule is a keyword
    between = names[1 : names.index("schedule")]
    assert "loss" in between and set(between) <= {"eval_env", "actor", "loss"}, between
    after = [params[n].kind for n in names[names.index("schedule") + 1 :]]
    assert all(k in (P.KEYWORD_ONLY, P.VAR_KEYWORD) for k in after)
    assert {"eval_env", "logger", "device"} <= set(names)
    if finetuner is not finetune_filtered_bc:  # the collector's: filtered BC rolls whole episodes out instead
        assert params["frames_per_batch"].kind == P.KEYWORD_ONLY
    if finetuner is finetune_best_of_n:  # its replay buffer: built from sizes, or the caller's
        assert all(params[n].kind == P.KEYWORD_ONLY for n in ("replay_buffer", "buffer_size", "batch_size", "seed"))
    assert not {"collector", "shutdown_collector"} & set(names)  # the old forms' inputs: not in the new one


def _chunk_env():
    return TransformedEnv(ContextualBandit(seed=3), ExecuteChunk(1, gamma=0.9))


def _caller_collector(env, actor, frames_per_batch):
    """The collector callers built before (the recipe's ``collector(env, actor, frames_per_batch)``)."""
    return Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1,
                     auto_register_policy_transforms=False)  # fmt: skip


def _same_points(a, b):
    def kept(point):  # the timings differ from run to run
        return {k: v for k, v in point.items() if not k.endswith("_s") and "per_s" not in k}

    assert [kept(p) for p in a["curve"]] == [kept(p) for p in b["curve"]]
    assert a["history"] == b["history"] and a["updates"] == b["updates"] and a["env_steps"] == b["env_steps"]


def _same_tensors(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def _no_deprecation(caught, name):
    assert not [w for w in caught if issubclass(w.category, DeprecationWarning) and name in str(w.message)]


@pytest.mark.parametrize("demos", [False, True], ids=["own_buffer", "demos_offline"])
def test_best_of_n_old_form_warns_and_is_the_same_run_as_the_new_form(demos):
    schedule = FinetuneSchedule(total_steps=48, eval_every=16, eval_episodes=4, progress=False)
    keywords = dict(utd_ratio=0.5, prefit_updates=4, gamma=0.9)

    def pieces():
        torch.manual_seed(0)
        policy = DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2)
        q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
        v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
        loss = IQLLoss(policy, q, v, num_qvalue_nets=2, expectile=0.7)
        return BestOfNActor(policy, LossQEnsemble(loss), num_samples=4), loss

    def demo_buffer():
        return offline_to_online_buffer(_bandit_demo_transitions(), online_capacity=100, batch_size=8)

    actor, loss = pieces()  # the old form, as the recipe called it: its collector, then its buffer
    collector = _caller_collector(_chunk_env(), actor, 16)
    rb_old = demo_buffer() if demos else TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    with pytest.warns(DeprecationWarning, match=r"call finetune_best_of_n\(env, actor, loss, schedule"):
        old = finetune_best_of_n(actor, loss, collector, rb_old, schedule, eval_env=ContextualBandit(seed=1),
                                 **keywords)  # fmt: skip
    old_state = loss.state_dict()

    actor, loss = pieces()  # the new form: the env, the buffer's sizes or the prebuilt buffer
    rb_new = demo_buffer() if demos else None
    buffer = {"replay_buffer": rb_new} if demos else {"buffer_size": 100, "batch_size": 8}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        new = finetune_best_of_n(_chunk_env(), actor, loss, schedule, frames_per_batch=16, **buffer,
                                 eval_env=ContextualBandit(seed=1), **keywords)  # fmt: skip
    _no_deprecation(caught, "finetune_best_of_n")
    _same_points(old, new)
    assert [p["num_samples"] for p in new["curve"]] == [1, 4, 4, 4]
    _same_tensors(old_state, loss.state_dict())
    if demos:
        online_old, online_new = rb_old.online_buffer, rb_new.online_buffer
        assert len(online_old) == len(online_new) == 48
        _same_tensors(dict(online_old[:48].items(True, True)), dict(online_new[:48].items(True, True)))


def test_dppo_old_form_warns_and_is_the_same_run_as_the_new_form():
    schedule = FinetuneSchedule(total_steps=48, eval_every=16, eval_episodes=4, progress=False)
    keywords = dict(num_epochs=2, minibatch_size=8, gamma=0.9, eval_env=ContextualBandit(seed=1))

    def pieces():
        torch.manual_seed(0)
        actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2),
                                    finetune_steps=2)  # fmt: skip
        critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
        return actor, DPPOLoss(actor, critic)

    actor, loss = pieces()
    with pytest.warns(DeprecationWarning, match=r"call finetune_dppo\(env, loss, schedule"):
        old = finetune_dppo(loss, _caller_collector(_chunk_env(), actor, 16), schedule, **keywords)
    old_state = loss.state_dict()
    actor, loss = pieces()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        new = finetune_dppo(_chunk_env(), loss, schedule, frames_per_batch=16, **keywords)
    _no_deprecation(caught, "finetune_dppo")
    _same_points(old, new)
    _same_tensors(old_state, loss.state_dict())
    assert new["updates"] > 0 and [p["env_steps"] for p in new["curve"]] == [0, 16, 32, 48]


def test_filtered_bc_old_form_warns_and_is_the_same_run_as_the_new_form():
    schedule = FinetuneSchedule(total_steps=32, eval_episodes=4, progress=False)
    keywords = dict(episodes_per_round=16, updates_per_round=3, batch_size=8,
                    eval_env=ContextualBandit(configs=range(5000, 5100)))  # fmt: skip

    def pieces():
        torch.manual_seed(0)
        policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
        return policy, ContextualBandit(radius=1.0, configs=range(1000, 2000), seed=0)  # a wide disc: kept episodes

    policy, env = pieces()
    with pytest.warns(DeprecationWarning, match=r"call finetune_filtered_bc\(env, loss, schedule"):
        old = finetune_filtered_bc(DiffusionLoss(policy), env, None, schedule, **keywords)
    old_state = policy.state_dict()
    policy, env = pieces()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        new = finetune_filtered_bc(env, DiffusionLoss(policy), schedule, demos=None, **keywords)
    _no_deprecation(caught, "finetune_filtered_bc")
    _same_points(old, new)
    assert new["updates"] > 0
    _same_tensors(old_state, policy.state_dict())


def test_old_keyword_forms_warn_and_conflicting_buffers_are_refused():
    torch.manual_seed(0)
    actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2),
                                finetune_steps=2)  # fmt: skip
    loss = DPPOLoss(actor, ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"]))
    schedule = FinetuneSchedule(total_steps=16, progress=False)
    with pytest.warns(DeprecationWarning, match="finetune_dppo"):  # collector= by name: the old form too
        out = finetune_dppo(loss=loss, collector=_caller_collector(_chunk_env(), actor, 16), schedule=schedule,
                            minibatch_size=8, gamma=0.9)  # fmt: skip
    assert out["env_steps"] == 16
    policy = DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2)
    iql = IQLLoss(policy, ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]),
                                        in_keys=["observation", "action"]),
                  ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"]),
                  num_qvalue_nets=2)  # fmt: skip
    bon = BestOfNActor(policy, LossQEnsemble(iql), num_samples=2)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
    with pytest.raises(TypeError, match="replay_buffer= or buffer_size="):
        finetune_best_of_n(_chunk_env(), bon, iql, schedule, replay_buffer=rb, batch_size=4)
    with pytest.warns(DeprecationWarning, match="total_steps"):  # the schedule's keywords: still their own warning
        out = finetune_best_of_n(_chunk_env(), bon, iql, frames_per_batch=8, buffer_size=10, batch_size=2, gamma=0.9,
                                 total_steps=8, progress=False)  # fmt: skip
    assert out["env_steps"] == 8


def test_the_seed_keyword_makes_a_new_form_run_reproducible():
    def run(global_seed):
        torch.manual_seed(0)
        actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2),
                                    finetune_steps=2)  # fmt: skip
        loss = DPPOLoss(actor, ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]),
                                             in_keys=["observation"]))  # fmt: skip
        torch.manual_seed(global_seed)  # whatever happened before the call
        finetune_dppo(_chunk_env(), loss, FinetuneSchedule(total_steps=32, progress=False), frames_per_batch=16,
                      seed=7, minibatch_size=8, gamma=0.9)  # fmt: skip
        return loss.state_dict()

    _same_tensors(run(1), run(2))
