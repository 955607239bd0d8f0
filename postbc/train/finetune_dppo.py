"""The DPPO finetuning loop: collect chunks on-policy, GAE with ``gamma ** h``, PPO epochs, evaluate.

Each iteration takes one batch from a TorchRL ``Collector`` whose env ends in
:class:`~postbc.transforms.ExecuteChunk` (one transition = one executed chunk of ``h`` base steps),
computes advantages once with the loss's GAE (``gamma ** executed_steps`` discounting, see
:mod:`postbc.losses.dppo`), runs ``num_epochs`` passes of shuffled minibatches of
``loss_objective + loss_critic`` (Adam, separate actor/critic learning rates, gradient clipping) and
evaluates the deterministic chain (DDIM ``eta = 0``) on held-out configurations every ``eval_every``
base-env steps. Env steps are counted as base-env steps: ``sum(("next", "executed_steps"))``.

Checkpoints and exact resume: a checkpoint is written right after a batch is collected (before its
updates) and holds the model, optimizer, counters, curve, global RNG states *and that batch*, so
resuming replays the pending update on the same data from the same state: the next update is
bit-identical to the uninterrupted run's. Envs cannot be snapshotted, so collection after a resume
restarts the collector's envs from a reset (statistically, not bitwise, the same run).

Example:
    >>> import torch
    >>> from torchrl.collectors import Collector
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.modules import MLP, ValueOperator
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.losses.dppo import DPPOLoss
    >>> from postbc.modules import DiffusionPolicy
    >>> from postbc.modules.dppo import DiffusionChainActor
    >>> from postbc.transforms import ExecuteChunk
    >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1, gamma=0.9))
    >>> actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2),
    ...                             finetune_steps=2)
    >>> critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    >>> collector = Collector(env, actor, frames_per_batch=16, total_frames=-1, auto_register_policy_transforms=False)
    >>> out = finetune_dppo(DPPOLoss(actor, critic), collector, num_batches=2, gamma=0.9, minibatch_size=8,
    ...                     eval_env=ContextualBandit(seed=1), eval_episodes=4, eval_every=16, progress=False)
    >>> out["env_steps"], [p["env_steps"] for p in out["curve"]]
    (32, [0, 16, 32])
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import torch
from torchrl.objectives.utils import ValueEstimators
from tqdm.auto import tqdm

from postbc import keys
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.loop_utils import batch_success, env_steps_of, log_scalars, loop_summary, run_evaluation

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------ the loop
def finetune_dppo(
    loss,
    collector,
    *,
    num_batches: int,
    num_epochs: int = 5,
    minibatch_size: int = 256,
    critic_warmup_batches: int = 0,
    lr_actor: float = 1e-4,
    lr_critic: float = 1e-3,
    max_grad_norm: float | None = 1.0,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    eval_env=None,
    eval_every: int = 10_000,
    eval_episodes: int = 20,
    eval_seed: int = 0,
    eval_policy=None,
    logger=None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 1,
    resume: bool = True,
    stop_after: int | None = None,
    shutdown_collector: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Finetune ``loss.actor_network`` (a DiffusionChainActor) with DPPO (or stock PPO) on ``collector``.

    Args:
        loss: a :class:`~postbc.losses.dppo.DPPOLoss` (or a stock ``ClipPPOLoss`` on a ``per_step=False``
            actor: the single-ratio baseline); its actor's trainable parameters get ``lr_actor``, the
            critic's ``lr_critic``.
        collector: a TorchRL ``Collector`` over an ExecuteChunk env with the same actor as policy
            (``total_frames=-1`` or at least ``num_batches`` batches).
        num_batches: collector batches (PPO iterations) of the whole run.
        num_epochs, minibatch_size: PPO passes over each batch and their minibatch size.
        critic_warmup_batches: the first batches train the critic only (``loss_critic``; the actor and
            its chain stay the pretrained policy), so the first policy update uses advantages from a
            critic fit to the policy's returns (DPPO's ``n_critic_warmup_itr``). Their env steps count.
        lr_actor, lr_critic, max_grad_norm: Adam learning rates and gradient clipping (``None``: off).
        gamma, lmbda: GAE discount per base step (``gamma ** h`` per chunk) and lambda per decision;
            ``gamma`` must match the ExecuteChunk env's in-chunk discount.
        eval_env: unbatched env on held-out configurations (no ExecuteChunk: ``evaluate`` adds it);
            ``None`` skips evaluation.
        eval_every: evaluate when this many more base-env steps have been collected (and at step 0).
        eval_episodes, eval_seed: episodes per evaluation and the env seed of each evaluation.
        eval_policy: policy evaluated (default ``actor.chunk_policy(deterministic=True)``).
        logger: a TorchRL logger (``log_scalar``); the x axis is base-env steps.
        checkpoint, checkpoint_every, resume: checkpoint path, written every ``checkpoint_every``
            batches right after collection; resume from it if it exists.
        stop_after: return after this many completed PPO iterations, once the next batch has been
            collected and checkpointed (a preempted job); a later call with the same arguments resumes.
        shutdown_collector: call ``collector.shutdown()`` at the end (the caller's torch thread count is
            restored afterwards: closing a TorchRL batched env raises it, which oversubscribes small machines).
        progress: tqdm bar over batches.

    Returns:
        dict with "curve" (list of evaluation points: "env_steps", "success_rate", "success_ci",
        "mean_return"), "env_steps", "batches", "updates", "history" (per-batch means of the loss
        outputs), "wall_time_s", "env_steps_per_s", "updates_per_s", "resumed_from", "stopped".
    """
    if num_batches < 1 or num_epochs < 1 or minibatch_size < 1 or critic_warmup_batches < 0:
        raise ValueError("finetune_dppo: num_batches, num_epochs and minibatch_size must be >= 1, "
                         "critic_warmup_batches >= 0")  # fmt: skip
    actor, critic = loss.actor_network, loss.critic_network
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
    if getattr(loss, "executed_steps_key", None) is None:  # stock ClipPPOLoss: set the chunk discount here
        loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))
    actor_params = [p for p in actor.parameters() if p.requires_grad]
    critic_params = [p for p in critic.parameters() if p.requires_grad]
    if not actor_params:
        raise ValueError("finetune_dppo: the actor has no trainable parameters")
    optimizer = torch.optim.Adam([{"params": actor_params, "lr": lr_actor}, {"params": critic_params, "lr": lr_critic}])
    if eval_policy is None and eval_env is not None:
        eval_policy = actor.chunk_policy(deterministic=True)
    action_steps = getattr(actor, "action_steps", None)

    state = {"batches": 0, "updates": 0, "env_steps": 0, "next_eval": 0, "curve": [], "history": []}
    pending, resumed_from = None, None
    if checkpoint is not None and resume and os.path.exists(checkpoint):
        ckpt = load_checkpoint(checkpoint)
        loss.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        state = ckpt["state"]
        pending = ckpt["pending"]
        set_rng_state(ckpt["rng"])
        resumed_from = state["batches"]
        log.info("finetune_dppo: resumed from %s after %d batches", checkpoint, resumed_from)

    def save(batch) -> None:
        save_checkpoint(
            {"model": loss.state_dict(), "optimizer": optimizer.state_dict(), "state": state, "pending": batch,
             "rng": rng_state()},
            checkpoint,
        )  # fmt: skip

    def maybe_evaluate() -> None:
        if eval_env is None or state["env_steps"] < state["next_eval"]:
            return
        point = run_evaluation(
            eval_policy,
            eval_env,
            eval_episodes,
            seed=eval_seed,
            action_steps=action_steps,
            env_steps=state["env_steps"],
        )
        state["curve"].append(point)
        state["next_eval"] = state["env_steps"] + eval_every
        log_scalars(logger, {"eval/success_rate": point["success_rate"], "eval/return": point["mean_return"]},
                    state["env_steps"])  # fmt: skip

    num_threads = torch.get_num_threads()
    t0, start_updates, start_steps = time.perf_counter(), state["updates"], state["env_steps"]
    bar = tqdm(total=num_batches, initial=state["batches"], disable=not progress, desc="dppo", dynamic_ncols=True)
    if pending is None:
        maybe_evaluate()
    iterator = iter(collector)
    stopped = False
    while state["batches"] < num_batches:
        if pending is None:
            batch = next(iterator)
            with torch.no_grad():
                loss.value_estimator(batch)  # advantage, value_target (*B, T, 1) with gamma ** h
            batch = batch.reshape(-1)  # (envs * T,) chunk transitions, after GAE ran along T
            state["env_steps"] += env_steps_of(batch)
            if checkpoint is not None and (state["batches"] % checkpoint_every == 0 or state["batches"] == stop_after):
                save(batch)
            if stop_after is not None and state["batches"] >= stop_after:
                stopped = True
                break
        else:
            batch, pending = pending, None
        # ---- PPO epochs on the batch (the critic alone during its warm-up)
        warmup = state["batches"] < critic_warmup_batches
        sums: dict[str, float] = {}
        n, count = batch.shape[0], 0
        for _ in range(num_epochs):
            for idx in torch.randperm(n).split(minibatch_size):
                out = loss(batch[idx])
                if warmup and "loss_critic" not in out:
                    raise ValueError("finetune_dppo: critic_warmup_batches needs a loss with a critic term")
                total = out.get("loss_critic", 0.0) + (0.0 if warmup else out["loss_objective"])
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                if max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
                    torch.nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
                optimizer.step()
                state["updates"] += 1
                count += 1
                for k, v in out.items():
                    if torch.is_tensor(v) and v.numel() == 1:
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
        collector.update_policy_weights_()
        state["batches"] += 1
        stats = {k: v / count for k, v in sums.items()}
        stats["train/success_rate"] = batch_success(batch)
        stats["env_steps"] = state["env_steps"]
        state["history"].append(stats)
        log_scalars(logger, {k: v for k, v in stats.items() if k != "env_steps"}, state["env_steps"])
        bar.update(1)
        bar.set_postfix(env_steps=state["env_steps"], ratio=f"{stats.get('mean_ratio', float('nan')):.3f}")
        maybe_evaluate()
    bar.close()
    if shutdown_collector:
        collector.shutdown()
        torch.set_num_threads(num_threads)  # closing a batched env raises the thread count
    return loop_summary(state, "batches", elapsed=time.perf_counter() - t0, start_steps=start_steps,
                        start_updates=start_updates, resumed_from=resumed_from, stopped=stopped)  # fmt: skip
