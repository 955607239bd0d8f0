"""The DSRL finetuning loop: a TorchRL collector on the noise-action env, off-policy updates, evals.

``finetune_dsrl(env, eval_env, actor, loss, FinetuneSchedule(total_steps=...))`` trains a noise actor on an env built
as ``base + ExecuteChunk(h) + NoiseToAction(policy)`` with either loss of :mod:`postbc.losses.dsrl`
(stock ``SACLoss`` for DSRL-SAC, :class:`~postbc.losses.dsrl_na.DSRLNALoss` for DSRL-NA):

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

The budget, the evaluation schedule, checkpoints, logs and resume are those of every finetuner,
:func:`postbc.train.driver.run_finetuning`; this module supplies :class:`DSRLFinetuner`. Env steps
are base-env steps (the sum of ``("next", "executed_steps")``); decisions (chunks) are counted
separately. A checkpoint holds the loss (actor, critics, targets, temperature), the optimizers, the
replay buffer with its sampler generator and the counters; resuming from it reproduces the next
update bit-exactly. The frozen pretrained policy is not in the checkpoint (it is not trained):
rebuild it from its own pretraining checkpoint.

With a DSRL-NA loss built with ``distill_cache=True`` every transition gets its distillation pair
(:meth:`~postbc.losses.dsrl_na.DSRLNALoss.distill_pairs`: a noise ``w ~ N(0, I)`` and its decoded chunk)
when it enters the replay buffer, drawn from a generator of the finetuner's own (``seed``-derived, in the
checkpoint); demo transitions get theirs when the buffer is built, from another seeded generator, so a
resume rebuilds the same ones. An update then decodes only the TD target's next chunk.

This module holds the finetuner and its :func:`finetune_dsrl` wrapper; the behaviour policies are in
:mod:`postbc.train.dsrl_policies`, the optimizer step in :mod:`postbc.train.dsrl_updater` and the replay
buffer and Monte Carlo returns in :mod:`postbc.train.dsrl_replay` (their names import from here too).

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
    >>> from postbc.train import FinetuneSchedule
    >>> schedule = FinetuneSchedule(total_steps=16, eval_every=8, eval_episodes=2, progress=False)
    >>> out = finetune_dsrl(env, eval_env, actor, loss, schedule, warmup_steps=8, batch_size=8)
    >>> [c["env_steps"] for c in out["curve"]][0], out["env_steps"] >= 16, out["updates"] > 0
    (0, True, True)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import RandomPolicy

from postbc import keys
from postbc.data import offline_to_online_buffer
from postbc.devices import as_device
from postbc.losses.dsrl_na import DSRLNALoss
from postbc.train.driver import Finetuner, env_steps_of, run_finetuning
from postbc.train.dsrl_policies import GaussianNoisePolicy, _BehaviourPolicy
from postbc.train.dsrl_replay import discounted_returns, make_replay_buffer
from postbc.train.dsrl_updater import DSRLUpdater
from postbc.train.schedule import FinetuneSchedule, resolve_schedule
from postbc.transforms.noise_to_action import NoiseToAction
from postbc.transforms.utils import find_transform

DISTILL_SEED = 0x9E3779B9
"""Offset of the seeds of the distillation-pair generators from ``seed`` (online rows; demos: +1)."""


def _env_keys(env) -> list:
    """The keys of one env transition (what the replay buffer stores)."""
    return list(env.fake_tensordict().keys(include_nested=True, leaves_only=True))


class DSRLFinetuner(Finetuner):
    """DSRL-SAC, DSRL-NA or SAC from scratch as a :class:`~postbc.train.driver.Finetuner`.

    One batch is ``frames_per_batch`` decisions of a TorchRL ``Collector`` (per env of a batched env),
    stored in the replay buffer; ``utd_ratio`` updates are owed per env step and paid after each batch
    once the warm-up is over (the warm-up's own ``utd_ratio * warmup_steps`` updates at once, critics
    only). Evaluations: the pretrained policy (:class:`GaussianNoisePolicy`, sampled) at env step 0,
    then the deterministic actor. See the module docstring and :func:`finetune_dsrl` for the arguments.
    """

    name = "dsrl"

    def __init__(
        self,
        env,
        actor,
        loss,
        *,
        warmup_steps: int = 0,
        utd_ratio: float = 1.0,
        batch_size: int = 256,
        buffer_size: int = 1_000_000,
        frames_per_batch: int = 1,
        lr: float = 3e-4,
        alpha_lr: float | None = None,
        tau: float = 0.005,
        max_grad_norm: float | None = None,
        seed: int = 0,
        demos=None,
        demo_fraction: float = 0.25,
        mc_prefit_updates: int = 0,
        collector_backend: str = "local",
        num_collectors: int = 1,
        device: torch.device | str | None = None,
    ) -> None:
        if utd_ratio < 0 or warmup_steps < 0 or mc_prefit_updates < 0:
            raise ValueError("finetune_dsrl: utd_ratio, warmup_steps and mc_prefit_updates must be >= 0")
        if mc_prefit_updates and not isinstance(loss, DSRLNALoss):
            raise ValueError("finetune_dsrl: mc_prefit_updates needs DSRLNALoss (it regresses the action critics Q^A)")
        if mc_prefit_updates and not warmup_steps:
            raise ValueError("finetune_dsrl: mc_prefit_updates fits the warm-up's returns; give warmup_steps > 0")
        self.env_fn = env if callable(env) and not isinstance(env, nn.Module) else None
        self.env = env() if self.env_fn is not None else env
        if collector_backend == "ray" and self.env_fn is None:
            raise TypeError("finetune_dsrl(collector_backend='ray'): give env as a picklable callable that builds it")
        self.collector_backend, self.num_collectors = collector_backend, int(num_collectors)
        if device is not None and collector_backend != "local":
            raise ValueError("finetune_dsrl: device= needs collector_backend='local' (the remote collectors run on "
                             "the CPU, where the weights they are sent must live)")  # fmt: skip
        # the actor, the loss (critics, targets, temperature) and a DSRL-NA loss's frozen decoder on `device`
        self.device = as_device(device)
        if self.device is not None:
            for module in (actor, loss, getattr(loss, "policy", None)):
                if module is not None:
                    module.to(self.device)
        self.actor, self.loss = actor, loss
        self.warmup_steps, self.utd_ratio, self.seed = int(warmup_steps), float(utd_ratio), int(seed)
        self.frames_per_batch = int(frames_per_batch)
        self.mc_prefit_updates, self.batch_size = int(mc_prefit_updates), int(batch_size)
        self.env_keys = _env_keys(self.env)
        # DSRL-NA with cached distillation pairs: written once per transition, here and in train()
        self.distill_cache = isinstance(loss, DSRLNALoss) and loss.distill_cache
        self.distill_generator = None
        if self.distill_cache:
            self.distill_generator = torch.Generator().manual_seed(self.seed + DISTILL_SEED)
            if demos is not None:  # a shallow copy gets the pairs; the same ones again on a resume
                demo_gen = torch.Generator().manual_seed(self.seed + DISTILL_SEED + 1)
                demos = loss.distill_pairs(demos.clone(recurse=False), generator=demo_gen)
        if demos is None:
            self.buffer = make_replay_buffer(buffer_size, batch_size, seed=seed, device=self.device)
        else:
            if not isinstance(loss, DSRLNALoss):
                raise ValueError(
                    "finetune_dsrl: demos need DSRLNALoss (SAC's critic reads the stored noise, which demos lack)"
                )
            self.buffer = offline_to_online_buffer(demos, online_capacity=buffer_size, batch_size=batch_size,
                                                   offline_fraction=demo_fraction)  # fmt: skip
        self.updater = DSRLUpdater(loss, lr=lr, alpha_lr=alpha_lr, tau=tau, max_grad_norm=max_grad_norm)
        self._settings = {"loss": type(loss).__name__, "warmup_steps": self.warmup_steps, "utd_ratio": self.utd_ratio,
                          "batch_size": self.batch_size, "buffer_size": int(buffer_size),
                          "frames_per_batch": self.frames_per_batch, "lr": float(lr),
                          "alpha_lr": None if alpha_lr is None else float(alpha_lr), "tau": float(tau),
                          "max_grad_norm": None if max_grad_norm is None else float(max_grad_norm),
                          "demo_fraction": None if demos is None else float(demo_fraction),
                          "mc_prefit_updates": self.mc_prefit_updates, "distill_cache": self.distill_cache}  # fmt: skip
        n2a = find_transform(self.env, NoiseToAction)
        if n2a is not None:
            self.warmup_policy = GaussianNoisePolicy(n2a.noise_dim, noise_bound=n2a.noise_bound,
                                                     unit_box=n2a.unit_box)
        else:  # plain SAC (e.g. from scratch on the chunk env): uniform over the action box
            self.warmup_policy = RandomPolicy(self.env.full_action_spec)
        self.behaviour = _BehaviourPolicy(actor, self.warmup_policy)
        if self.device is not None:  # all of it on the collector's policy_device, or TorchRL would act with a copy
            self.behaviour.to(self.device)
        self.counters: dict[str, Any] = {"decisions": 0, "owed": 0.0, "mc_prefit": 0}
        self.collector = self.iterator = None

    def settings(self) -> dict[str, Any]:
        return dict(self._settings)

    @property
    def restart_after_checkpoint(self) -> bool:  # a local collector on one env: resumes are bit-exact
        return self.collector_backend == "local" and self.env.batch_size.numel() <= 1

    def at_episode_boundary(self, batch: TensorDictBase) -> bool:
        if self.env.batch_size.numel() > 1:  # a batched env's episodes rarely end together: checkpoint anyway
            return True
        return bool(batch.get((keys.NEXT, keys.DONE))[-1].all())

    def start(self, env_steps: int) -> None:
        from postbc.distributed.collectors import make_collector  # here: Ray and its helpers load only when used

        self.behaviour.warmup = env_steps < self.warmup_steps
        per_env = self.frames_per_batch * max(1, self.env.batch_size.numel())
        remote = self.collector_backend == "ray"
        self.collector = make_collector(
            self.env_fn if remote else self.env, self.behaviour, frames_per_batch=per_env * self.num_collectors,
            backend=self.collector_backend, num_collectors=self.num_collectors,
            seed=self.seed + self.counters["decisions"], exploration_type=ExplorationType.RANDOM,
            policy_device=self.device,
        )  # fmt: skip
        self.iterator = iter(self.collector)

    def collect(self) -> TensorDictBase:
        return next(self.iterator).select(*self.env_keys, strict=False).reshape(-1)  # (N,) decisions

    def _sync_collector(self) -> None:
        """Send the actor's weights (and the warm-up switch) to remote collectors; local ones share the module."""
        if self.collector_backend != "local" and self.collector is not None:
            self.collector.update_policy_weights_()

    def train(self, batch: TensorDictBase, env_steps: int) -> dict[str, float]:
        if self.distill_cache:  # a shallow copy: the driver's batch (a checkpoint's pending one) stays as collected
            batch = self.loss.distill_pairs(batch.clone(recurse=False), generator=self.distill_generator)
        self.buffer.extend(batch)
        self.counters["decisions"] += batch.numel()
        self.counters["owed"] += self.utd_ratio * env_steps_of(batch)  # warm-up steps too: paid when it ends
        if env_steps < self.warmup_steps:
            return {"updates": 0}
        self.behaviour.warmup = False
        try:
            return self._update()
        finally:
            self._sync_collector()

    def _update(self) -> dict[str, float]:
        prefit_updates = int(self.utd_ratio * self.warmup_steps)
        sums: dict[str, float] = {}
        prefit: dict[str, float] = {}
        if self.mc_prefit_updates and not self.counters.get("mc_prefit", 0):  # .get: checkpoints from before it
            prefit["loss_mc_prefit"] = self._mc_prefit()
            self.counters["mc_prefit"] = self.mc_prefit_updates
        n = 0
        while self.counters["owed"] >= 1.0:
            # the warm-up's own updates fit the critic alone (to the pretrained policy's values)
            sample = self.buffer.sample()
            if self.device is not None and sample.device != self.device:  # demos mixed in: sampled on the CPU
                sample = sample.to(self.device)
            stats = self.updater.update(sample, critic_only=self.updater.num_updates < prefit_updates)
            self.counters["owed"] -= 1.0
            n += 1
            for k, v in stats.items():
                sums[k] = sums.get(k, 0.0) + v
        return {"updates": n, **{k: v / n for k, v in sums.items()}, **prefit}

    def _warmup_returns(self) -> tuple[TensorDictBase, torch.Tensor]:
        """The warm-up's transitions with complete episodes, and their Monte Carlo returns ``[N]``."""
        online = getattr(self.buffer, "online_buffer", self.buffer)
        rows = online.storage.get(torch.arange(len(online)))  # (T,) in the order collected
        num_envs, fpb = max(1, self.env.batch_size.numel()), self.frames_per_batch
        # each collection stored [num_envs, fpb] env-major: regroup into one stream per env
        streams = rows.reshape(-1, num_envs, fpb).transpose(0, 1).contiguous().reshape(num_envs, -1)  # (E, T/E)
        nxt, k = keys.NEXT, self.loss.tensor_keys
        # episode ends: "done"; a buffer reduced to the loss's keys (demos mixed in) keeps only "terminated"
        end_key = (nxt, keys.DONE) if (nxt, keys.DONE) in rows.keys(True) else (nxt, k.terminated)
        kept, returns = [], []
        for stream in streams.unbind(0):  # (T/E,) one env's transitions in order
            g, complete = discounted_returns(
                stream.get((nxt, k.reward)).reshape(-1), stream.get((nxt, k.executed_steps)).reshape(-1),
                stream.get(end_key).reshape(-1), self.loss.gamma,
            )  # fmt: skip
            kept.append(stream[complete])
            returns.append(g[complete])
        return torch.cat(kept), torch.cat(returns)

    def _mc_prefit(self) -> float:
        """``mc_prefit_updates`` regressions of ``Q^A`` on the warm-up's Monte Carlo returns, then a hard target copy.

        TD alone moves the critics' level towards the returns by about ``tau * (1 - gamma_eff)`` per update
        (target copy rate times the per-decision contraction): ~1e-4 with ``tau`` 0.01 and ~40-decision
        episodes, i.e. ~10^4 updates per e-fold, more than a 50k-step run at UTD 0.1 makes. Fitting the
        behaviour policy's own returns first starts TD at the right scale and ranking.
        """
        rows, returns = self._warmup_returns()
        if rows.numel() == 0:
            raise RuntimeError("finetune_dsrl: mc_prefit_updates, but no warm-up episode ended; raise warmup_steps")
        gen = torch.Generator().manual_seed(self.seed)
        total = 0.0
        for _ in range(self.mc_prefit_updates):
            idx = torch.randint(rows.numel(), (self.batch_size,), generator=gen)
            picked, target = rows[idx], returns[idx]
            if self.device is not None:
                picked, target = picked.to(self.device), target.to(self.device)
            loss = self.loss.return_regression_loss(picked, target)
            self.updater.apply_gradients(loss, ("critic",))
            total += float(loss.detach())
        self.loss.sync_target_critics()
        return total / self.mc_prefit_updates

    def evaluation_policy(self, pretrained: bool):
        # the curve's first point is the pretrained policy itself (w ~ N(0, I), clipped), sampled
        return self.warmup_policy if pretrained and isinstance(self.warmup_policy, GaussianNoisePolicy) else self.actor

    def point_info(self, pretrained: bool) -> dict[str, Any]:
        return {"decisions": self.counters["decisions"]}

    def state_dict(self) -> dict[str, Any]:
        state = {
            "loss": self.loss.state_dict(),
            "updater": self.updater.state_dict(),
            "buffer": getattr(self.buffer, "online_buffer", self.buffer).state_dict(),  # demos (offline) are rebuilt
            "counters": dict(self.counters),
        }
        if self.distill_generator is not None:
            state["distill_generator"] = self.distill_generator.get_state()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if ("distill_generator" in state) != self.distill_cache:
            written, here = ("with", "without") if "distill_generator" in state else ("without", "with")
            raise ValueError(
                f"DSRLFinetuner: the checkpoint was written {written} cached distillation pairs and this loss runs "
                f"{here} them (DSRLNALoss distill_cache); its replay buffer's rows do not fit: resume with the same "
                "setting or start over"
            )
        if self.distill_generator is not None:
            self.distill_generator.set_state(state["distill_generator"])
        self.loss.load_state_dict(state["loss"])
        self.updater.load_state_dict(state["updater"])
        getattr(self.buffer, "online_buffer", self.buffer).load_state_dict(state["buffer"])
        self.counters = dict(state["counters"])

    def close(self) -> None:
        if self.collector is not None:
            self.collector.shutdown()
            self.collector = self.iterator = None


def finetune_dsrl(
    env,
    eval_env,
    actor,
    loss,
    schedule: FinetuneSchedule | None = None,
    *,
    warmup_steps: int = 0,
    utd_ratio: float = 1.0,
    batch_size: int = 256,
    buffer_size: int = 1_000_000,
    frames_per_batch: int = 1,
    lr: float = 3e-4,
    alpha_lr: float | None = None,
    tau: float = 0.005,
    max_grad_norm: float | None = None,
    logger=None,
    seed: int = 0,
    demos=None,
    demo_fraction: float = 0.25,
    mc_prefit_updates: int = 0,
    collector_backend: str = "local",
    num_collectors: int = 1,
    device: torch.device | str | None = None,
    **schedule_keywords: Any,
) -> dict[str, Any]:
    """DSRL finetuning of ``actor`` on ``env`` for ``schedule.total_steps`` base-env steps.

    ``finetune_dsrl(env, eval_env, actor, loss, schedule, *, frames_per_batch=1, batch_size=256,
    buffer_size=1_000_000, seed=0, ...)``, the convention of every finetuner (:mod:`postbc.train.call_forms`;
    ``eval_env`` second, its form since its first version). Builds a :class:`DSRLFinetuner` (its collector
    and replay buffer) and runs it with :func:`~postbc.train.driver.run_finetuning`.

    Args:
        env: the noise-action training env (``base + ExecuteChunk + NoiseToAction``), or a callable
            returning it (what ``Collector`` accepts); unbatched or batched. A chunk env without
            ``NoiseToAction`` trains plain SAC (:func:`~postbc.losses.dsrl.make_chunk_sac`).
        eval_env: the same construction on held-out configurations (``configs="eval"``), or None.
        actor: the noise actor (e.g. from :func:`~postbc.losses.dsrl.make_dsrl_sac`); its parameters are
            the ones ``loss`` trains.
        loss: ``SACLoss`` (DSRL-SAC) or :class:`~postbc.losses.dsrl_na.DSRLNALoss`.
        schedule: the budget, evaluation points, checkpoints, resume and progress
            (:class:`~postbc.train.FinetuneSchedule`), run by :func:`~postbc.train.driver.run_finetuning`.
        warmup_steps: env steps collected with :class:`GaussianNoisePolicy`, before any update.
        utd_ratio: gradient steps per env step (DSRL on Robomimic: 20 per 16 env steps = 1.25).
        batch_size: the replay buffer's sample size (transitions = decisions).
        buffer_size: the replay buffer's capacity.
        frames_per_batch: decisions per collector batch (per env for a batched env).
        lr: see :class:`DSRLUpdater`.
        alpha_lr: see :class:`DSRLUpdater` (default ``lr``).
        tau: see :class:`DSRLUpdater`.
        max_grad_norm: see :class:`DSRLUpdater`.
        seed: seeds torch, the env (``set_seed``), the replay buffer's generator and, with DSRL-NA's
            ``distill_cache``, the generators of the distillation pairs (:data:`DISTILL_SEED`).
        demos: DSRL-NA only: demonstrations as chunk transitions in the env's layout (the keys the loss
            reads; the noise entry a placeholder, which ``DSRLNALoss`` never reads); every batch then
            draws ``demo_fraction`` of its rows from them (TorchRL's ``OfflineToOnlineReplayBuffer``),
            so the action critic ``Q^A`` learns from the executed demo chunks too. Collected
            transitions are reduced to the demos' keys.
        mc_prefit_updates: DSRL-NA only: when the warm-up ends, this many regressions of ``Q^A`` on the
            Monte Carlo returns of the warm-up's complete episodes, then a hard copy into the target
            critics, before the warm-up's own TD updates (0: none). See :meth:`DSRLFinetuner._mc_prefit`.
        collector_backend: "local" (one TorchRL ``Collector`` in this process) or "ray" (remote collectors
            through TorchRL's ``RayCollector``, the actor's weights sent after every batch of updates;
            ``env`` must then be a picklable callable). See :func:`postbc.distributed.make_collector`.
        num_collectors: the number of remote collectors with "ray"; ``frames_per_batch`` is per collector.
        logger: a TorchRL logger (``log_scalar``, see :func:`~postbc.train.driver.run_finetuning`).
        **schedule_keywords: deprecated: the schedule's fields as keywords (``total_steps=...``), the form
            before :class:`~postbc.train.FinetuneSchedule`; they warn and build one.
        device: where the actor, the loss (critics, targets, temperature; DSRL-NA's frozen decoder ``loss.policy``)
            and the replay buffer live and train (they are moved there); the envs stay on the CPU and the
            collector moves the data to and from the actor (``Collector(policy_device=device)``), evaluations
            too. Demos (``demos``) stay on the CPU and their batches are moved. ``None``: where the modules
            already are (the CPU for fresh ones); the local collector backend only.

    Returns:
        :func:`~postbc.train.driver.run_finetuning`'s dict; its points also carry "decisions" and the
        window means of the loss outputs ("alpha", "entropy", "loss_qvalue", ...).
    """
    schedule = resolve_schedule("finetune_dsrl", schedule, schedule_keywords)
    torch.manual_seed(seed)
    finetuner = DSRLFinetuner(
        env, actor, loss, warmup_steps=warmup_steps, utd_ratio=utd_ratio, batch_size=batch_size,
        buffer_size=buffer_size, frames_per_batch=frames_per_batch, lr=lr, alpha_lr=alpha_lr, tau=tau,
        max_grad_norm=max_grad_norm, seed=seed, demos=demos, demo_fraction=demo_fraction,
        mc_prefit_updates=mc_prefit_updates, collector_backend=collector_backend, num_collectors=num_collectors,
        device=device,
    )  # fmt: skip
    out = run_finetuning(finetuner, schedule, eval_env=eval_env, logger=logger)
    out["decisions"] = finetuner.counters["decisions"]
    return out
