"""The DSRL finetuning loop: a TorchRL collector on the noise-action env, off-policy updates, evals.

``finetune_dsrl(env, eval_env, actor, loss, total_steps=...)`` trains a noise actor on an env built
as ``base + ExecuteChunk(h) + NoiseToAction(policy)`` with either loss of :mod:`postbc.losses.dsrl`
(stock ``SACLoss`` for DSRL-SAC, :class:`~postbc.losses.dsrl.DSRLNALoss` for DSRL-NA):

1. warm-up: for the first ``warmup_steps`` env steps the behaviour policy is
   :class:`GaussianNoisePolicy` (``w ~ N(0, I)`` clipped to the noise box: the pretrained policy's own
   action distribution, DSRL's warm-up), not the collector's uniform random actions; on an env
   without ``NoiseToAction`` (plain SAC on the chunk env, :func:`~postbc.losses.dsrl.make_chunk_sac`)
   the warm-up is uniform over the action box. When it ends, its ``utd_ratio * warmup_steps``
   updates run at once and train the critics only (the actor and temperature stay put), so the
   actor's first step follows a critic fit to the pretrained policy's own returns;
2. then the actor samples ``w ~ pi_W(.|s)``; every collected batch of decisions goes to a
   ``TensorDictReplayBuffer``, and ``utd_ratio`` gradient steps are taken per *env step*;
3. the curve's first point is the pretrained policy (the warm-up policy, sampled); then every
   ``eval_every`` env steps the deterministic actor (``w = b tanh(loc)``) is evaluated on
   ``eval_env`` (held-out configurations) with :func:`postbc.evaluate.evaluate`.

Env steps are base-env steps (the sum of ``("next", "executed_steps")``); decisions (chunks) are
counted separately. A checkpoint (atomic) holds the loss (actor, critics, targets, temperature),
the optimizers, the replay buffer with its sampler generator, the global RNG states and the
counters; resuming from it reproduces the next update bit-exactly. The env itself is not saved: a
resumed run starts fresh episodes. The frozen pretrained policy is not in the checkpoint either
(it is not trained): rebuild it from its own pretraining checkpoint.

Example:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.losses.dsrl import make_dsrl_sac
    >>> from postbc.modules.diffusion import DiffusionPolicy
    >>> from postbc.transforms import ExecuteChunk
    >>> from postbc.transforms.noise_to_action import NoiseToAction
    >>> def make(configs, seed):
    ...     env = TransformedEnv(ContextualBandit(max_steps=4, configs=configs, seed=seed), ExecuteChunk(2))
    ...     return env.append_transform(NoiseToAction(policy))
    >>> policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    >>> env, eval_env = make(None, 0), make(range(100, 110), 1)
    >>> actor, qvalue, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    >>> out = finetune_dsrl(env, eval_env, actor, loss, total_steps=16, warmup_steps=8, batch_size=8,
    ...                     eval_every=8, eval_episodes=2, progress=False)
    >>> [c["env_steps"] for c in out["curve"]][0], out["env_steps"] >= 16, out["grad_steps"] > 0
    (0, True, True)
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import RandomPolicy
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from postbc import keys
from postbc.data import offline_to_online_buffer
from postbc.evaluate import evaluate
from postbc.losses.dsrl import DSRLNALoss, find_transform
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.loop_utils import per_second
from postbc.transforms.noise_to_action import NoiseToAction

log = logging.getLogger(__name__)


class GaussianNoisePolicy(TensorDictModuleBase):
    """DSRL's warm-up policy: ``w ~ N(0, I)`` of size ``noise_dim``, clipped to ``[-b, b]``.

    Through :class:`~postbc.transforms.noise_to_action.NoiseToAction` this plays the pretrained
    policy itself (up to the clip). Draws from ``generator`` if given, else from the global RNG.

    Keys read: ``observation_key`` (for the batch shape). Keys written: ``action_key`` ``[*B, noise_dim]``.

    >>> from tensordict import TensorDict
    >>> td = GaussianNoisePolicy(6, noise_bound=1.5)(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))
    >>> td["action"].shape, bool(td["action"].abs().max() <= 1.5)
    (torch.Size([4, 6]), True)
    """

    def __init__(
        self,
        noise_dim: int,
        *,
        noise_bound: float = 1.5,
        generator: torch.Generator | None = None,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
    ) -> None:
        super().__init__()
        self.noise_dim, self.noise_bound, self.generator = int(noise_dim), float(noise_bound), generator
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys, self.out_keys = [observation_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        shape = (*tensordict.batch_size, self.noise_dim)  # (*B, H*A)
        w = torch.randn(shape, generator=self.generator, device=obs.device, dtype=obs.dtype)
        return tensordict.set(self.action_key, w.clamp(-self.noise_bound, self.noise_bound))


class _BehaviourPolicy(TensorDictModuleBase):
    """Warm-up policy while ``warmup`` is True, then the actor; writes only the action key.

    Only the action is written (not the actor's loc/scale/log-prob), so warm-up and actor batches
    have the same keys in the replay buffer.
    """

    def __init__(self, actor, warmup_policy, action_key: NestedKey = keys.ACTION) -> None:
        super().__init__()
        self.actor, self.warmup_policy, self.action_key = actor, warmup_policy, action_key
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *getattr(warmup_policy, "in_keys", [])]))
        self.out_keys = [action_key]
        self.warmup = True

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        source = self.warmup_policy if self.warmup else self.actor
        out = source(tensordict.select(*self.in_keys, strict=False).copy())
        return tensordict.set(self.action_key, out.get(self.action_key))


class DSRLUpdater:
    """One optimizer step on a DSRL loss: Adam per parameter group, gradient clipping, ``SoftUpdate``.

    Groups: the actor (``actor_network_params``), the temperature (``log_alpha``) and the critics
    (every other trainable parameter of the loss: ``Q`` for SAC, ``Q^A`` and ``Q^W`` for DSRL-NA).
    One step minimizes the sum of the loss's ``loss_*`` outputs; the losses detach what must not
    receive a gradient (the critics in the actor loss, the log-prob in the temperature loss).

    Args:
        loss: ``SACLoss`` or :class:`~postbc.losses.dsrl.DSRLNALoss`.
        lr, actor_lr, alpha_lr: Adam learning rates (the last two default to ``lr``).
        tau: Polyak rate of the target critics (``SoftUpdate(loss, tau=tau)``).
        grad_clip: max gradient norm per group (None: no clipping).

    >>> from torchrl.envs import TransformedEnv
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.losses.dsrl import make_dsrl_na
    >>> from postbc.modules.diffusion import DiffusionPolicy
    >>> from postbc.transforms import ExecuteChunk
    >>> from postbc.transforms.noise_to_action import NoiseToAction
    >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
    >>> _ = env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, width=16, num_blocks=1)))
    >>> actor, qa, qw, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    >>> updater = DSRLUpdater(loss, lr=1e-3)
    >>> stats = updater.update(env.rollout(8, actor, break_when_any_done=False))
    >>> sorted(updater.optimizers), updater.num_updates
    (['actor', 'alpha', 'critic'], 1)
    """

    def __init__(
        self,
        loss: nn.Module,
        *,
        lr: float = 3e-4,
        actor_lr: float | None = None,
        alpha_lr: float | None = None,
        tau: float = 0.005,
        grad_clip: float | None = None,
    ) -> None:
        self.loss = loss
        groups: dict[str, list[nn.Parameter]] = {"actor": [], "critic": [], "alpha": []}
        for name, p in loss.named_parameters():
            if not p.requires_grad:
                continue
            if name.startswith("actor_network_params"):
                groups["actor"].append(p)
            elif name == "log_alpha":
                groups["alpha"].append(p)
            else:
                groups["critic"].append(p)
        if not groups["actor"] or not groups["critic"]:
            raise ValueError(
                f"DSRLUpdater: the loss needs trainable actor and critic parameters; got "
                f"{ {k: len(v) for k, v in groups.items()} }"
            )
        rates = {
            "actor": lr if actor_lr is None else actor_lr,
            "critic": lr,
            "alpha": lr if alpha_lr is None else alpha_lr,
        }
        self.optimizers = {k: torch.optim.Adam(v, lr=rates[k]) for k, v in groups.items() if v}
        self.groups = groups
        self.target_updater = SoftUpdate(loss, tau=tau)
        self.grad_clip = grad_clip
        self.num_updates = 0

    def update(self, batch: TensorDictBase, *, critic_only: bool = False) -> dict[str, float]:
        """One gradient step on ``batch``; returns the scalar outputs of the loss (floats) and grad norms.

        With ``critic_only`` only the critic losses are minimized, so the actor and the temperature get
        no gradient and keep their values: the critic pre-fit on warm-up data, which evaluates the
        behaviour policy.
        """
        out = self.loss(batch)
        skipped = ("loss_actor", "loss_alpha") if critic_only else ()
        total = sum(v for k, v in out.items() if k.startswith("loss_") and k not in skipped)
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        stats = {k: float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.numel() == 1}
        for name in self.optimizers:
            norm = torch.nn.utils.clip_grad_norm_(
                self.groups[name], self.grad_clip if self.grad_clip is not None else float("inf")
            )
            stats[f"grad_norm_{name}"] = float(norm)
        for opt in self.optimizers.values():
            opt.step()  # parameters without a gradient (the actor's during a pre-fit) are skipped
        self.target_updater.step()
        self.num_updates += 1
        return stats

    def state_dict(self) -> dict[str, Any]:
        return {"optimizers": {k: v.state_dict() for k, v in self.optimizers.items()}, "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if set(state["optimizers"]) != set(self.optimizers):
            raise KeyError(
                f"optimizer groups differ: checkpoint {sorted(state['optimizers'])}, here {sorted(self.optimizers)}"
            )
        for k, v in state["optimizers"].items():
            self.optimizers[k].load_state_dict(v)
        self.num_updates = int(state["num_updates"])


def make_replay_buffer(size: int, batch_size: int, *, seed: int = 0) -> TensorDictReplayBuffer:
    """Uniform ``TensorDictReplayBuffer`` of ``size`` transitions with its own seeded generator."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(size)),
        sampler=RandomSampler(),
        batch_size=int(batch_size),
        generator=torch.Generator().manual_seed(int(seed)),
    )


def save_dsrl_checkpoint(path, *, loss, updater: DSRLUpdater, buffer, counters: dict[str, Any]) -> None:
    """Atomically save what an exact resume needs (see the module docstring)."""
    save_checkpoint(
        {
            "loss": loss.state_dict(),
            "updater": updater.state_dict(),
            "buffer": getattr(buffer, "online_buffer", buffer).state_dict(),  # demos (offline) are rebuilt
            "rng": rng_state(),
            "counters": dict(counters),
        },
        path,
    )


def load_dsrl_checkpoint(path, *, loss, updater: DSRLUpdater, buffer) -> dict[str, Any]:
    """Restore a :func:`save_dsrl_checkpoint` into built objects (and the global RNG); returns the counters."""
    state = load_checkpoint(path)
    loss.load_state_dict(state["loss"])
    updater.load_state_dict(state["updater"])
    getattr(buffer, "online_buffer", buffer).load_state_dict(state["buffer"])
    set_rng_state(state["rng"])
    return state["counters"]


def _env_keys(env) -> list:
    """The keys of one env transition (what the replay buffer stores)."""
    return list(env.fake_tensordict().keys(include_nested=True, leaves_only=True))


# training statistics copied into each curve point (window means), to read a run without its logs
_CURVE_DIAGNOSTICS = ("alpha", "entropy", "loss_qvalue", "loss_actor", "q_action", "q_noise")


def _evaluate(actor, eval_env, episodes: int, seed: int, mode=ExplorationType.DETERMINISTIC) -> dict[str, Any]:
    with set_exploration_type(mode), torch.no_grad():
        return evaluate(actor, eval_env, episodes, seed=seed, progress=False)


def finetune_dsrl(
    env,
    eval_env,
    actor,
    loss,
    *,
    total_steps: int,
    warmup_steps: int = 0,
    utd_ratio: float = 1.0,
    batch_size: int = 256,
    buffer_size: int = 1_000_000,
    frames_per_batch: int = 1,
    lr: float = 3e-4,
    alpha_lr: float | None = None,
    tau: float = 0.005,
    grad_clip: float | None = None,
    eval_every: int | None = None,
    eval_episodes: int = 10,
    eval_seed: int = 12345,
    logger=None,
    log_every: int = 100,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int | None = None,
    resume: bool = True,
    stop_after: int | None = None,
    progress: bool = True,
    seed: int = 0,
    demos=None,
    demo_fraction: float = 0.25,
) -> dict[str, Any]:
    """DSRL finetuning of ``actor`` on ``env`` for ``total_steps`` base-env steps.

    Args:
        env: the noise-action training env (``base + ExecuteChunk + NoiseToAction``), or a callable
            returning it (what ``Collector`` accepts); unbatched or batched. A chunk env without
            ``NoiseToAction`` trains plain SAC (:func:`~postbc.losses.dsrl.make_chunk_sac`).
        eval_env: the same construction on held-out configurations (``configs="eval"``), or None.
        actor: the noise actor (e.g. from :func:`~postbc.losses.dsrl.make_dsrl_sac`); its parameters are
            the ones ``loss`` trains.
        loss: ``SACLoss`` (DSRL-SAC) or :class:`~postbc.losses.dsrl.DSRLNALoss`.
        total_steps: base-env steps of the run (sum of ``("next", "executed_steps")``).
        warmup_steps: env steps collected with :class:`GaussianNoisePolicy`, before any update.
        utd_ratio: gradient steps per env step (DSRL on Robomimic: 20 per 16 env steps = 1.25).
        batch_size, buffer_size: replay-buffer sample size and capacity (transitions = decisions).
        frames_per_batch: decisions per collector batch (per env for a batched env).
        lr, alpha_lr, tau, grad_clip: see :class:`DSRLUpdater` (``alpha_lr`` defaults to ``lr``).
        eval_every: evaluate every this many env steps (and at 0 and at the end); None: only at the end.
        eval_episodes, eval_seed: episodes per evaluation, and the eval env's seed (the same each time).
        logger: a TorchRL logger; ``log_scalar(name, value, step=env_steps)`` for losses (window means
            every ``log_every`` gradient steps) and evaluations ("eval/success_rate", ...).
        checkpoint: checkpoint path, written every ``checkpoint_every`` env steps (default ``eval_every``)
            and at the end; with ``resume`` an existing one is continued.
        stop_after: return once this many env steps are done (a preempted job; resumable).
        progress: tqdm bar over env steps.
        seed: seeds torch, the env (``set_seed``) and the replay buffer's generator.
        demos: DSRL-NA only: demonstrations as chunk transitions in the env's layout (the keys the loss
            reads; the noise entry a placeholder, which ``DSRLNALoss`` never reads); every batch then
            draws ``demo_fraction`` of its rows from them (TorchRL's ``OfflineToOnlineReplayBuffer``),
            so the action critic ``Q^A`` learns from the executed demo chunks too. Collected
            transitions are reduced to the demos' keys.

    Returns:
        dict with "curve" (one entry per evaluation: env_steps, decisions, grad_steps, success_rate,
        success_ci, mean_return, wall_time_s), "env_steps", "decisions", "grad_steps", "wall_time_s",
        "env_steps_per_s", "grad_steps_per_s", "final" (the last evaluation or None), "last_stats",
        "resumed_from" (env steps or None), "stopped".
    """
    if total_steps < 1:
        raise ValueError(f"finetune_dsrl: total_steps must be >= 1, got {total_steps}")
    if utd_ratio < 0 or warmup_steps < 0:
        raise ValueError("finetune_dsrl: utd_ratio and warmup_steps must be >= 0")
    if eval_every is not None and eval_every < 1:
        raise ValueError(f"finetune_dsrl: eval_every must be >= 1 or None, got {eval_every}")
    env = env() if callable(env) and not isinstance(env, nn.Module) else env
    torch.manual_seed(seed)
    env_keys = _env_keys(env)
    if demos is None:
        buffer = make_replay_buffer(buffer_size, batch_size, seed=seed)
    else:
        if not isinstance(loss, DSRLNALoss):
            raise ValueError(
                "finetune_dsrl: demos need DSRLNALoss (SAC's critic reads the stored noise, which demos lack)"
            )
        buffer = offline_to_online_buffer(demos, online_capacity=buffer_size, batch_size=batch_size,
                                          offline_fraction=demo_fraction)  # fmt: skip
    updater = DSRLUpdater(loss, lr=lr, alpha_lr=alpha_lr, tau=tau, grad_clip=grad_clip)
    n2a = find_transform(env, NoiseToAction)
    if n2a is not None:
        warmup_policy = GaussianNoisePolicy(n2a.noise_dim, noise_bound=n2a.noise_bound)
    else:  # plain SAC (e.g. from scratch on the chunk env): uniform over the action box
        warmup_policy = RandomPolicy(env.full_action_spec)
    behaviour = _BehaviourPolicy(actor, warmup_policy)
    checkpoint_every = checkpoint_every if checkpoint_every is not None else eval_every

    counters: dict[str, Any] = {"env_steps": 0, "decisions": 0, "grad_steps": 0, "owed": 0.0, "curve": []}
    resumed_from = None
    if checkpoint is not None and resume and os.path.exists(checkpoint):
        counters = load_dsrl_checkpoint(checkpoint, loss=loss, updater=updater, buffer=buffer)
        resumed_from = counters["env_steps"]
        log.info("finetune_dsrl: resumed from %s at env step %d", checkpoint, resumed_from)
    curve: list[dict[str, Any]] = counters["curve"]

    def state() -> dict[str, Any]:
        return {**counters, "curve": curve}

    t0 = time.perf_counter()
    elapsed0 = curve[-1]["wall_time_s"] if curve else 0.0

    def run_eval() -> None:
        if eval_env is None:
            return
        if counters["env_steps"] == 0 and n2a is not None:
            # the curve's first point is the pretrained policy itself (w ~ N(0, I), clipped), sampled
            res = _evaluate(warmup_policy, eval_env, eval_episodes, eval_seed, ExplorationType.RANDOM)
        else:
            res = _evaluate(actor, eval_env, eval_episodes, eval_seed)
        entry = {
            "env_steps": counters["env_steps"],
            "decisions": counters["decisions"],
            "grad_steps": counters["grad_steps"],
            "success_rate": res["success_rate"],
            "success_ci": res["success_ci"],
            "mean_return": res["mean_return"],
            "successes": res["successes"],  # per episode, for comparisons paired by config
            "config_ids": res["config_ids"],
            "wall_time_s": elapsed0 + time.perf_counter() - t0,
        }
        recent = {k: sum(v) / len(v) for k, v in window.items() if v} or last_stats  # since the last log point
        entry.update({k: v for k, v in recent.items() if k in _CURVE_DIAGNOSTICS})
        curve.append(entry)
        if logger is not None:
            for k in ("success_rate", "mean_return"):
                logger.log_scalar(f"eval/{k}", entry[k], step=entry["env_steps"])
        bar.set_postfix(success=f"{entry['success_rate']:.2f}", grad_steps=counters["grad_steps"])

    end = total_steps if stop_after is None else min(total_steps, int(stop_after))
    bar = tqdm(total=total_steps, initial=counters["env_steps"], disable=not progress, desc="dsrl", dynamic_ncols=True)
    window: dict[str, list[float]] = {}
    last_stats: dict[str, float] = {}
    if not curve and eval_every is not None:
        run_eval()
    next_eval = _next_multiple(counters["env_steps"], eval_every)
    next_ckpt = _next_multiple(counters["env_steps"], checkpoint_every)

    behaviour.warmup = counters["env_steps"] < warmup_steps
    if counters["env_steps"] >= end:
        bar.close()
        return _summary(
            counters, curve, 0.0, counters["env_steps"], counters["grad_steps"], {}, resumed_from, total_steps
        )
    collector = Collector(
        env,
        behaviour,
        frames_per_batch=frames_per_batch * max(1, env.batch_size.numel()),
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    collector.set_seed(seed + counters["decisions"])
    start_env, start_grad = counters["env_steps"], counters["grad_steps"]
    prefit_updates = int(utd_ratio * warmup_steps)
    try:
        for batch in collector:
            if counters["env_steps"] >= end:
                break
            batch = batch.select(*env_keys, strict=False).reshape(-1)  # (N,) decisions
            buffer.extend(batch)
            nxt = batch.get(keys.NEXT)
            if (keys.NEXT, keys.EXECUTED_STEPS) in batch.keys(True):
                new_steps = int(nxt.get(keys.EXECUTED_STEPS).sum())
            else:
                new_steps = batch.numel()
            counters["env_steps"] += new_steps
            counters["decisions"] += batch.numel()
            bar.update(new_steps)
            counters["owed"] += utd_ratio * new_steps  # warm-up steps too: paid at once when warm-up ends
            if counters["env_steps"] >= warmup_steps:
                behaviour.warmup = False
                while counters["owed"] >= 1.0 and len(buffer) >= 1:
                    # the warm-up's own updates fit the critic alone (to the pretrained policy's values)
                    stats = updater.update(buffer.sample(), critic_only=counters["grad_steps"] < prefit_updates)
                    counters["owed"] -= 1.0
                    counters["grad_steps"] += 1
                    for k, v in stats.items():
                        window.setdefault(k, []).append(v)
                    if counters["grad_steps"] % log_every == 0:
                        last_stats = {k: sum(v) / len(v) for k, v in window.items()}
                        window = {}
                        if logger is not None:
                            for k, v in last_stats.items():
                                logger.log_scalar(f"train/{k}", v, step=counters["env_steps"])
            done = counters["env_steps"] >= end
            if next_eval is not None and (counters["env_steps"] >= next_eval or done):
                run_eval()
                next_eval = _next_multiple(counters["env_steps"], eval_every)
            if checkpoint is not None and (done or (next_ckpt is not None and counters["env_steps"] >= next_ckpt)):
                save_dsrl_checkpoint(checkpoint, loss=loss, updater=updater, buffer=buffer, counters=state())
                next_ckpt = _next_multiple(counters["env_steps"], checkpoint_every)
            if done:
                break
    finally:
        collector.shutdown()
        bar.close()
    if eval_every is None and eval_env is not None:
        run_eval()
        if checkpoint is not None:
            save_dsrl_checkpoint(checkpoint, loss=loss, updater=updater, buffer=buffer, counters=state())
    if window:
        last_stats = {k: sum(v) / len(v) for k, v in window.items()}
    return _summary(
        counters, curve, time.perf_counter() - t0, start_env, start_grad, last_stats, resumed_from, total_steps
    )


def _summary(counters, curve, elapsed, start_env, start_grad, last_stats, resumed_from, total_steps) -> dict[str, Any]:
    return {
        "curve": curve,
        "env_steps": counters["env_steps"],
        "decisions": counters["decisions"],
        "grad_steps": counters["grad_steps"],
        "wall_time_s": elapsed,
        "env_steps_per_s": per_second(counters["env_steps"] - start_env, elapsed),
        "grad_steps_per_s": per_second(counters["grad_steps"] - start_grad, elapsed),
        "final": curve[-1] if curve else None,
        "last_stats": last_stats,
        "resumed_from": resumed_from,
        "stopped": counters["env_steps"] < total_steps,
    }


def _next_multiple(x: int, every: int | None) -> int | None:
    """The smallest multiple of ``every`` strictly above ``x`` (None if ``every`` is None)."""
    if every is None:
        return None
    return (x // every + 1) * every
