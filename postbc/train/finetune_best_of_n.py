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
set to ``("next", "executed_steps")``). Build the loss with ``num_qvalue_nets=1`` so that the actor's
``qvalue`` module *is* the trained critic (a stacked ensemble would train copies).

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
    >>> from postbc.modules.best_of_n import BestOfNActor
    >>> from postbc.transforms import ExecuteChunk
    >>> policy = DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2)
    >>> q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
    >>> v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    >>> actor = BestOfNActor(policy, q, num_samples=4)
    >>> loss = IQLLoss(policy, q, v, num_qvalue_nets=1, expectile=0.7)
    >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1, gamma=0.9))
    >>> collector = Collector(env, actor, frames_per_batch=16, total_frames=-1, auto_register_policy_transforms=False)
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    >>> out = finetune_best_of_n(actor, loss, collector, rb, num_rounds=2, gamma=0.9,
    ...                          eval_env=ContextualBandit(seed=1), eval_episodes=4, progress=False)
    >>> out["env_steps"], out["updates"], [p["env_steps"] for p in out["curve"]]
    (32, 32, [0, 16, 32])
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import torch
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators
from tqdm.auto import tqdm

from postbc import keys
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.loop_utils import batch_success, env_steps_of, log_scalars, loop_summary, run_evaluation

log = logging.getLogger(__name__)


def finetune_best_of_n(
    actor,
    loss,
    collector,
    replay_buffer,
    *,
    num_rounds: int,
    utd_ratio: float = 1.0,
    base_rounds: int = 1,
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
        loss: ``IQLLoss(actor.policy, actor.qvalue, value_net, num_qvalue_nets=1, expectile=...)``.
        collector: a TorchRL ``Collector`` over an ExecuteChunk env with ``actor`` as policy; one batch
            per round (``total_frames=-1`` or enough for ``num_rounds`` batches).
        replay_buffer: a TensorDict replay buffer with a ``batch_size``; every round's data is added.
        num_rounds: collect / fit / evaluate rounds.
        utd_ratio: critic gradient steps per collected chunk transition (update-to-data ratio).
        base_rounds: the first rounds collect with the base policy (N = 1).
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
    if num_rounds < 1 or utd_ratio < 0:
        raise ValueError("finetune_best_of_n: num_rounds must be >= 1 and utd_ratio >= 0")
    if getattr(loss, "num_qvalue_nets", 1) != 1:
        raise ValueError(
            "finetune_best_of_n: build IQLLoss with num_qvalue_nets=1 "
            "so that the actor's qvalue module is the trained critic"
        )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))
    params = [p for p in actor.qvalue.parameters() if p.requires_grad]
    params += [p for p in loss.value_network.parameters() if p.requires_grad]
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
        replay_buffer.load_state_dict(ckpt["buffer"])
        state = ckpt["state"]
        set_rng_state(ckpt["rng"])
        pending, resumed_from = True, state["rounds"]
        log.info("finetune_best_of_n: resumed from %s after %d rounds", checkpoint, resumed_from)

    def save() -> None:
        save_checkpoint(
            {"model": loss.state_dict(), "optimizer": optimizer.state_dict(), "buffer": replay_buffer.state_dict(),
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
    bar = tqdm(total=num_rounds, initial=state["rounds"], disable=not progress, desc="best-of-n", dynamic_ncols=True)
    if not pending:
        evaluate_now(1)  # the base policy = Best-of-1
    iterator = iter(collector)
    stopped = False
    try:
        while state["rounds"] < num_rounds:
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
            num_updates = int(round(utd_ratio * state["last_batch_frames"]))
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
            evaluate_now(num_samples)
            bar.update(1)
            bar.set_postfix(env_steps=state["env_steps"], loss_q=f"{stats['loss_qvalue']:.3g}")
    finally:
        actor.num_samples = num_samples
        bar.close()
        if shutdown_collector:
            collector.shutdown()
            torch.set_num_threads(num_threads)  # closing a batched env raises the thread count
    return loop_summary(state, "rounds", elapsed=time.perf_counter() - t0, start_steps=start_steps,
                        start_updates=start_updates, resumed_from=resumed_from, stopped=stopped)  # fmt: skip
