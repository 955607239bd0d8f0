"""The Best-of-N finetuning loop: collect, fit an IQL critic, act greedily among N policy chunks.

Rounds ``r = 0, 1, ...``: collect one collector batch (the first ``base_rounds`` rounds with the base
policy, ``actor.num_samples = 1``; later rounds with Best-of-N, N = the actor's ``num_samples``) into
the replay buffer (the data accumulates), then fit the critic with ``utd_ratio`` gradient steps per
collected chunk transition, then evaluate Best-of-N on held-out configurations. The policy itself is
never updated; only ``Q(s, a_{:h})`` and ``V(s)`` learn.

The critic objective is IQL's (Kostrikov et al. 2022), run through TorchRL's
:class:`~torchrl.objectives.IQLLoss` without its actor term (``value_loss`` + ``qvalue_loss``; the
actor loss would need a log-prob, Best-of-N does not):

.. math::

    \\mathcal{L}_V = \\mathbb{E}\\, |\\tau - 1(\\bar Q(s, a) - V(s) < 0)|\\, (\\bar Q(s, a) - V(s))^2, \\qquad
    \\mathcal{L}_Q = \\mathbb{E}\\, \\big(Q(s, a) - R - \\gamma^{h} (1 - d) V(s')\\big)^2

with ``tau`` the expectile (0.5-0.9 in PostBC), ``bar Q`` a Polyak-averaged target (``tau_target``),
``R`` the chunk's discounted reward and ``h`` its executed length (TD0's ``steps_to_next_obs`` key is
set to ``("next", "executed_steps")``). With ``num_qvalue_nets = K >= 2`` (the default of IQL) the
loss trains K heads and its V target uses their minimum; the actor must then score with those heads,
``BestOfNActor(policy, LossQEnsemble(loss), N)`` (min over heads by default), so that the argmax never
runs on an untrained copy. ``num_qvalue_nets=1`` with the actor's own ``qvalue`` module also works.

The critic's data: ``replay_buffer`` may be a :func:`postbc.data.offline_to_online_buffer` whose
offline part holds the demonstrations as chunk transitions (:func:`postbc.data.chunk_transitions`);
collected batches then go to its online part, reduced to the offline data's keys. The first
``base_rounds`` rounds collect with the base policy and are followed by ``prefit_updates`` extra
critic updates, so the first Best-of-N decision uses a critic fit on the demos and the base rollouts.

Checkpoints hold the critic, optimizer, target, replay buffer, counters, curve and RNG states and are
written right after a round's collection, so the following critic fit resumes bit-exactly (collection
after a resume restarts the envs from a reset).

Example:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.collectors import Collector
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.modules import MLP, ValueOperator
    >>> from torchrl.objectives import IQLLoss
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.modules import DiffusionPolicy
    >>> from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble
    >>> from postbc.transforms import ExecuteChunk
    >>> policy = DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2)
    >>> q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
    >>> v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    >>> loss = IQLLoss(policy, q, v, num_qvalue_nets=2, expectile=0.7)
    >>> actor = BestOfNActor(policy, LossQEnsemble(loss), num_samples=4)
    >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1, gamma=0.9))
    >>> collector = Collector(env, actor, frames_per_batch=16, total_frames=-1, auto_register_policy_transforms=False)
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    >>> out = finetune_best_of_n(actor, loss, collector, rb, num_rounds=2, gamma=0.9, prefit_updates=10,
    ...                          eval_env=ContextualBandit(seed=1), eval_episodes=4, progress=False)
    >>> out["env_steps"], out["updates"], [p["env_steps"] for p in out["curve"]]
    (32, 42, [0, 16, 32])
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import IQLLoss, SoftUpdate
from torchrl.objectives.utils import ValueEstimators
from tqdm.auto import tqdm

from postbc import keys
from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.loop_utils import batch_success, env_steps_of, log_scalars, loop_summary, run_evaluation

log = logging.getLogger(__name__)


def make_best_of_n(
    policy,
    qvalue,
    value,
    num_samples: int,
    *,
    num_qvalue_nets: int = 2,
    expectile: float = 0.7,
    aggregate: str = "min",
    action_steps: int | None = None,
    critic_observation_key=keys.OBSERVATION,
) -> tuple[BestOfNActor, IQLLoss]:
    """The TorchRL pieces of Q-ranked Best-of-N: ``(actor, loss)`` for :func:`finetune_best_of_n`.

    ``loss`` is TorchRL's ``IQLLoss`` over ``num_qvalue_nets`` heads built from the ``qvalue`` template
    (``Q(critic observation, flat executed chunk)``) and ``value`` (``V(critic observation)``); ``actor``
    ranks ``num_samples`` chunks of the frozen ``policy`` by ``aggregate`` over those very heads
    (:class:`~postbc.modules.best_of_n.LossQEnsemble`). No policy parameter enters the loss: its
    actor slot holds a parameter-free stand-in that declares the critic's observation key, because
    ``IQLLoss.qvalue_loss`` keeps only its actor's in_keys (plus "next" and the action) of a batch, so
    a critic reading another key than the policy would otherwise receive nothing.

    Example:
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1, num_inference_steps=2)
        >>> q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
        >>> v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
        >>> actor, loss = make_best_of_n(policy, q, v, 8, action_steps=1)
        >>> actor.num_samples, tuple(loss.qvalue_network_params.batch_size)
        (8, (2,))
        >>> sum(p.numel() for p in loss.actor_network_params.values(True, True))  # no policy weights in the loss
        0
    """
    loss = best_of_n_loss(qvalue, value, num_qvalue_nets=num_qvalue_nets, expectile=expectile,
                          critic_observation_key=critic_observation_key)  # fmt: skip
    actor = BestOfNActor(policy, LossQEnsemble(loss, aggregate=aggregate), num_samples, action_steps=action_steps,
                         critic_observation_key=critic_observation_key)  # fmt: skip
    return actor, loss


def best_of_n_loss(qvalue, value, *, num_qvalue_nets: int = 2, expectile: float = 0.7,
                   critic_observation_key=keys.OBSERVATION) -> IQLLoss:  # fmt: skip
    """The critic half of :func:`make_best_of_n`: ``IQLLoss`` with a parameter-free stand-in actor."""
    stand_in = TensorDictModule(nn.Identity(), in_keys=[critic_observation_key], out_keys=["_iql_actor_unused"])
    return IQLLoss(stand_in, qvalue, value, num_qvalue_nets=num_qvalue_nets, expectile=expectile)


def _check_critic(actor, loss) -> None:
    """The actor must rank with the heads the loss trains (an argmax over an untrained copy is noise)."""
    qvalue = actor.qvalue
    if isinstance(qvalue, LossQEnsemble):
        if qvalue.loss is not loss:
            raise ValueError("finetune_best_of_n: actor.qvalue is a LossQEnsemble of another loss")
        return
    if getattr(loss, "num_qvalue_nets", 1) != 1:
        raise ValueError(
            f"finetune_best_of_n: the loss trains {loss.num_qvalue_nets} Q heads; score with them, "
            "BestOfNActor(policy, LossQEnsemble(loss), N), or build IQLLoss with num_qvalue_nets=1"
        )
    trained = {id(p) for p in loss.qvalue_network_params.values(True, True)}
    if not all(id(p) in trained for p in qvalue.parameters()):
        raise ValueError("finetune_best_of_n: actor.qvalue's parameters are not the ones the loss trains")


def finetune_best_of_n(
    actor,
    loss,
    collector,
    replay_buffer,
    *,
    num_rounds: int | None = None,
    total_steps: int | None = None,
    eval_every: int | None = None,
    utd_ratio: float = 1.0,
    base_rounds: int = 1,
    prefit_updates: int = 0,
    lr: float = 3e-4,
    tau_target: float = 0.005,
    max_grad_norm: float | None = None,
    gamma: float = 0.99,
    eval_env=None,
    eval_episodes: int = 20,
    eval_seed: int = 0,
    logger=None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = True,
    stop_after: int | None = None,
    shutdown_collector: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Fit the Best-of-N critic in collect / fit / evaluate rounds (see the module docstring).

    Args:
        actor: a :class:`~postbc.modules.best_of_n.BestOfNActor` (also the collector's policy).
        loss: ``IQLLoss(actor.policy, q_template, value_net, num_qvalue_nets=K, expectile=...)``, with
            ``actor.qvalue = LossQEnsemble(loss)`` (or ``K = 1`` and ``q_template = actor.qvalue``).
        collector: a TorchRL ``Collector`` over an ExecuteChunk env with ``actor`` as policy; one batch
            per round (``total_frames=-1`` or enough for ``num_rounds`` batches).
        replay_buffer: a TensorDict replay buffer with a ``batch_size``, or an
            ``OfflineToOnlineReplayBuffer`` (demos offline); every round's data is added (online).
        num_rounds: collect / fit / evaluate rounds.
        total_steps: the budget in base-env steps (the executed steps, warm-up and base rounds included):
            no round starts once it is spent. Give ``num_rounds``, ``total_steps`` or both.
        eval_every: evaluate after the first round that reaches each multiple of this many env steps, and
            after the last round (``None``: after every round).
        utd_ratio: critic gradient steps per collected chunk transition (update-to-data ratio).
        base_rounds: the first rounds collect with the base policy (N = 1).
        prefit_updates: extra critic updates after the last base round, before any Best-of-N decision.
        lr, tau_target, max_grad_norm: Adam learning rate of Q and V, Polyak rate of the target Q,
            gradient clipping (``None``: off).
        gamma: per-base-step discount (``gamma ** h`` per chunk); must match the ExecuteChunk env's.
        eval_env, eval_episodes, eval_seed: held-out evaluation (``None`` skips it); evaluated before
            the first round (the base policy) and after every round (Best-of-N with the current critic).
        logger: TorchRL logger (``log_scalar``; x axis = base-env steps).
        checkpoint, resume: checkpoint path (written after every round's collection) and resume switch.
        stop_after: return after this many completed rounds, once the next round's data is collected
            and checkpointed; a later call resumes.
        shutdown_collector: call ``collector.shutdown()`` at the end (then restore torch's thread count,
            which closing a TorchRL batched env raises).
        progress: tqdm bar over rounds.

    Returns:
        dict with "curve" (evaluation points: "env_steps", "success_rate", "success_ci", "mean_return",
        "num_samples"), "env_steps", "rounds", "updates", "history" (per-round means of the critic
        losses), "wall_time_s", "env_steps_per_s", "updates_per_s", "resumed_from", "stopped".
    """
    if num_rounds is None and total_steps is None:
        raise ValueError("finetune_best_of_n: give num_rounds, total_steps or both")
    if (num_rounds is not None and num_rounds < 1) or (total_steps is not None and total_steps < 1):
        raise ValueError("finetune_best_of_n: num_rounds and total_steps must be >= 1")
    if utd_ratio < 0 or prefit_updates < 0 or (eval_every is not None and eval_every < 1):
        raise ValueError("finetune_best_of_n: utd_ratio and prefit_updates must be >= 0, eval_every >= 1")
    _check_critic(actor, loss)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))
    params = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    params += [p for p in loss.value_network_params.values(True, True) if p.requires_grad]
    online = getattr(replay_buffer, "online_buffer", replay_buffer)  # the part that grows and is saved
    optimizer = torch.optim.Adam(params, lr=lr)
    updater = SoftUpdate(loss, tau=tau_target)
    num_samples = actor.num_samples
    eval_policy = actor.chunk_policy()
    action_steps = actor.action_steps

    state = {"rounds": 0, "updates": 0, "env_steps": 0, "curve": [], "history": []}
    pending, resumed_from = False, None
    if checkpoint is not None and resume and os.path.exists(checkpoint):
        ckpt = load_checkpoint(checkpoint)
        loss.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        online.load_state_dict(ckpt["buffer"])
        state = ckpt["state"]
        set_rng_state(ckpt["rng"])
        pending, resumed_from = True, state["rounds"]
        log.info("finetune_best_of_n: resumed from %s after %d rounds", checkpoint, resumed_from)

    def save() -> None:
        save_checkpoint(
            {"model": loss.state_dict(), "optimizer": optimizer.state_dict(), "buffer": online.state_dict(),
             "state": state, "rng": rng_state()},
            checkpoint,
        )  # fmt: skip

    def evaluate_now(n: int) -> None:
        if eval_env is None:
            return
        actor.num_samples = n
        point = run_evaluation(
            eval_policy,
            eval_env,
            eval_episodes,
            seed=eval_seed,
            action_steps=action_steps,
            env_steps=state["env_steps"],
        )
        point["num_samples"] = n
        state["curve"].append(point)
        log_scalars(logger, {"eval/success_rate": point["success_rate"], "eval/return": point["mean_return"]},
                    state["env_steps"])  # fmt: skip

    num_threads = torch.get_num_threads()
    t0, start_updates, start_steps = time.perf_counter(), state["updates"], state["env_steps"]

    def more_rounds() -> bool:
        return (num_rounds is None or state["rounds"] < num_rounds) and (
            total_steps is None or state["env_steps"] < total_steps
        )

    def evaluation_due() -> bool:
        if eval_every is None or not more_rounds():
            return True
        last = state["curve"][-1]["env_steps"] if state["curve"] else 0
        return state["env_steps"] // eval_every > last // eval_every

    bar = tqdm(total=total_steps or num_rounds, initial=state["env_steps"] if total_steps else state["rounds"],
               disable=not progress, desc="best-of-n", dynamic_ncols=True)  # fmt: skip
    if not pending:
        evaluate_now(1)  # the base policy = Best-of-1
    iterator = iter(collector)
    stopped = False
    try:
        while pending or more_rounds():
            if not pending:
                actor.num_samples = 1 if state["rounds"] < base_rounds else num_samples
                batch = next(iterator).reshape(-1)  # (envs * T,) chunk transitions
                replay_buffer.extend(batch)
                state["env_steps"] += env_steps_of(batch)
                state["last_batch_frames"] = batch.numel()
                state["last_train_success"] = batch_success(batch)
                if checkpoint is not None:
                    save()
                if stop_after is not None and state["rounds"] >= stop_after:
                    stopped = True
                    break
            pending = False
            # ---- fit the critic
            prefit = prefit_updates if state["rounds"] == base_rounds - 1 else 0  # before the first Best-of-N round
            num_updates = int(round(utd_ratio * state["last_batch_frames"])) + prefit
            sums = {"loss_qvalue": 0.0, "loss_value": 0.0}
            for _ in range(num_updates):
                sample = replay_buffer.sample()
                loss_q, _ = loss.qvalue_loss(sample)
                loss_v, _ = loss.value_loss(sample)
                optimizer.zero_grad(set_to_none=True)
                (loss_q + loss_v).backward()
                if max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
                optimizer.step()
                updater.step()
                state["updates"] += 1
                sums["loss_qvalue"] += float(loss_q.detach())
                sums["loss_value"] += float(loss_v.detach())
            state["rounds"] += 1
            stats = {k: v / max(num_updates, 1) for k, v in sums.items()}
            stats["train/success_rate"] = state["last_train_success"]
            stats["env_steps"] = state["env_steps"]
            state["history"].append(stats)
            log_scalars(logger, {k: v for k, v in stats.items() if k != "env_steps"}, state["env_steps"])
            if evaluation_due():
                evaluate_now(num_samples)
            bar.n = state["env_steps"] if total_steps else state["rounds"]
            bar.refresh()
            bar.set_postfix(env_steps=state["env_steps"], loss_q=f"{stats['loss_qvalue']:.3g}")
    finally:
        actor.num_samples = num_samples
        bar.close()
        if shutdown_collector:
            collector.shutdown()
            torch.set_num_threads(num_threads)  # closing a batched env raises the thread count
    return loop_summary(state, "rounds", elapsed=time.perf_counter() - t0, start_steps=start_steps,
                        start_updates=start_updates, resumed_from=resumed_from, stopped=stopped)  # fmt: skip
