"""The pretraining loop: AdamW, warm-up + cosine LR, gradient clipping, EMA, logging, exact resume.

``pretrain(loss, buffer, steps=...)`` draws ``buffer.sample()`` each step, minimizes the sum of the
loss module's ``loss_*`` outputs and keeps an exponential moving average (EMA) of the weights with
the warm-up of Chi et al.'s ``EMAModel``: at the k-th update (k = 0, 1, ...)

.. math::

    \\text{decay}_k = \\operatorname{clip}\\big(1 - (1 + \\max(k - 1, 0) / \\gamma)^{-p},\\ 0,\\ d_{\\max}\\big),
    \\qquad \\bar\\theta \\leftarrow \\text{decay}_k \\bar\\theta + (1 - \\text{decay}_k) \\theta

with ``gamma = 1``, ``p = ema_power = 0.75`` and ``d_max = 0.9999``. The learning rate warms up
linearly for ``warmup_steps`` and then follows a half cosine to 0 (a ``LambdaLR``).

Data-parallel (``data_parallel=True``, one process per rank under ``torchrun``, see
:mod:`postbc.distributed.ddp`): every rank samples the same batch of ``B`` rows from its own copy of the
buffer (seeded alike), draws the loss's per-row noise for all ``B`` rows
(:meth:`~postbc.losses.base.ChunkBCLoss.draw_noise`), keeps its ``B / W`` rows and runs the loss through
``torch.nn.parallel.DistributedDataParallel``, which averages the gradients. So ``W`` ranks take exactly
the steps of one process on ``B`` rows (when every row holds as many valid entries, e.g. unpadded
chunks: the losses average over valid entries per shard). Rank 0 alone writes checkpoints, logs and
shows the bar; the returned stats are averaged over the ranks.

At return the policy holds the EMA weights; the raw weights stay in the checkpoint. A checkpoint
holds the raw and EMA weights, optimizer, scheduler, step, the global RNG states and
``buffer.state_dict()`` (storage, sampler, transforms, e.g. the noise generator of
:class:`~postbc.transforms.PosteriorNoise`), so resuming from it gives bit-identical weights.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> from postbc.losses import RegressionLoss
    >>> from postbc.modules import RegressionPolicy
    >>> data = TensorDict(observation=torch.randn(64, 3), action=torch.rand(64, 1, 2) * 2 - 1, batch_size=[64])
    >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
    >>> _ = buffer.extend(data)
    >>> loss = RegressionLoss(RegressionPolicy(3, 2, width=16, num_blocks=1))
    >>> stats = pretrain(loss, buffer, steps=20, progress=False)
    >>> stats["step"], "loss_regression" in stats
    (20, True)
"""

from __future__ import annotations

import functools
import logging
import math
import os
import time
from typing import Any

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel
from tqdm.auto import tqdm

from postbc.train.checkpoint import check_same_run, load_checkpoint, rng_state, save_checkpoint, set_rng_state

log = logging.getLogger(__name__)


def ema_decay(step: int, *, power: float = 0.75, inv_gamma: float = 1.0, max_value: float = 0.9999) -> float:
    """Chi et al.'s EMA warm-up: ``1 - (1 + max(step - 1, 0) / inv_gamma) ** -power``, clipped to [0, max_value].

    >>> ema_decay(0), ema_decay(1), round(ema_decay(2), 3), ema_decay(10**9)
    (0.0, 0.0, 0.405, 0.9999)
    """
    k = max(int(step) - 1, 0)
    if k <= 0:
        return 0.0
    return min(max(1.0 - (1.0 + k / inv_gamma) ** -power, 0.0), max_value)


def _ema_multi_avg(averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged, *, power: float):
    """In-place EMA update of all parameters at once (``AveragedModel``'s ``multi_avg_fn`` hook)."""
    decay = ema_decay(int(num_averaged), power=power)
    torch._foreach_lerp_(averaged, current, 1.0 - decay)  # a <- a + (1 - decay) (c - a)


def warmup_cosine(step: int, *, warmup_steps: int, total_steps: int) -> float:
    """LR multiplier: linear warm-up to 1 over ``warmup_steps``, then a half cosine to 0 at ``total_steps``.

    >>> [round(warmup_cosine(s, warmup_steps=2, total_steps=10), 2) for s in (0, 1, 2, 6, 10)]
    [0.0, 0.5, 1.0, 0.5, 0.0]
    """
    if step < warmup_steps:
        return step / max(1, warmup_steps)
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))


def _scalar_losses(out) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.numel() == 1}


def pretrain(
    loss: nn.Module,
    buffer,
    *,
    steps: int,
    lr: float = 1e-4,
    weight_decay: float = 1e-6,
    betas: tuple[float, float] = (0.95, 0.999),
    warmup_steps: int | None = None,
    ema: bool = True,
    ema_power: float = 0.75,
    max_grad_norm: float | None = 1.0,
    logger=None,
    log_every: int = 100,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 1000,
    resume: bool = True,
    stop_after: int | None = None,
    progress: bool = True,
    data_parallel: bool = False,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """Train ``loss``'s parameters (the policy's) on ``buffer.sample()`` batches for ``steps`` updates.

    Args:
        loss: a loss module (e.g. :class:`~postbc.losses.DiffusionLoss`); its ``loss_*`` outputs are summed.
        buffer: a replay buffer with a ``batch_size`` (``sample()`` returns one batch) and ``state_dict()``.
        steps: total number of optimizer updates of the run (the LR schedule spans them).
        lr: AdamW's learning rate (default 1e-4, Chi et al.'s).
        weight_decay: AdamW's weight decay (default 1e-6, Chi et al.'s).
        betas: AdamW's betas (default (0.95, 0.999), Chi et al.'s).
        warmup_steps: linear LR warm-up; default ``min(500, steps // 10)``.
        ema: keep an EMA (see the module docstring) and load it into the policy at the end.
        ema_power: ``p`` of the EMA warm-up (0.75).
        max_grad_norm: max gradient norm (``None``: no clipping; the norm is still logged).
        logger: a TorchRL logger (``CSVLogger``, ``WandbLogger``, ...): ``log_scalar(name, value, step=)``.
        log_every: log window means of every scalar output, "lr", "grad_norm", "ema_decay" every this many steps.
        checkpoint: path of the checkpoint file; written every ``checkpoint_every`` steps and at the end.
        resume: if ``checkpoint`` exists, continue from it (exactly; see the module docstring). The checkpoint
            records the run's settings (``steps``, ``lr``, ``weight_decay``, ``betas``, ``warmup_steps``, ``ema``,
            ``ema_power``, ``max_grad_norm``, the buffer's ``batch_size``); a resume with other values raises
            ``ValueError`` naming them (a resume cannot change the schedule it continues).
        stop_after: return after this global step (as a preempted job would; checkpointed if
            ``checkpoint`` is set); a later call with the same arguments resumes.
        progress: show a tqdm progress bar.
        data_parallel: DDP over the initialized default process group (see the module docstring); the
            buffer's ``batch_size`` is the global batch and must divide by the world size.
        device: where the loss (the policy) lives and trains: it is moved there first (``loss.to(device)``) and
            every sampled batch is moved to it (the buffer may stay on the CPU); ``None``: where the loss's
            parameters already are (a freshly built one: the CPU).

    Returns:
        Final stats: "step", the last window's mean of every scalar loss output, "lr", "grad_norm",
        "ema_decay", "wall_time_s", "steps_per_s", "resumed_from" (step or None), "stopped" (bool).
    """
    if steps < 1:
        raise ValueError(f"pretrain: steps must be >= 1, got {steps}")
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"pretrain: lr must be a finite number > 0, got {lr}")
    if log_every < 1 or checkpoint_every < 1:
        raise ValueError("pretrain: log_every and checkpoint_every must be >= 1")
    if device is not None:
        loss.to(device)
    params = [p for p in loss.parameters() if p.requires_grad]
    if not params:
        raise ValueError("pretrain: the loss module has no trainable parameters")
    device = params[0].device
    rank, world, model = 0, 1, loss
    if data_parallel:  # imported here: postbc.distributed imports postbc.train
        from postbc.distributed.ddp import data_parallel_model, mean_over_ranks, shard_rows

        rank, world, model = data_parallel_model(loss)
    warmup_steps = min(500, steps // 10) if warmup_steps is None else int(warmup_steps)
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, betas=betas, foreach=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, functools.partial(warmup_cosine, warmup_steps=warmup_steps, total_steps=steps)
    )
    ema_model = (
        AveragedModel(loss, multi_avg_fn=functools.partial(_ema_multi_avg, power=ema_power), use_buffers=False)
        if ema
        else None
    )

    # what a resume must continue unchanged: the schedule, the optimizer, the EMA, the batch
    run = {"steps": int(steps), "lr": float(lr), "weight_decay": float(weight_decay),
           "betas": [float(b) for b in betas], "warmup_steps": int(warmup_steps), "ema": bool(ema),
           "ema_power": float(ema_power),
           "max_grad_norm": None if max_grad_norm is None else float(max_grad_norm),
           "batch_size": getattr(buffer, "batch_size", None)}  # fmt: skip
    step, resumed_from = 0, None
    if checkpoint is not None and resume and os.path.exists(checkpoint):
        state = load_checkpoint(checkpoint, map_location=device)
        check_same_run(state.get("run"), run, checkpoint, "pretrain")
        loss.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if ema_model is not None:
            if state.get("ema") is None:
                raise KeyError(f"checkpoint {checkpoint!r} has no EMA state but ema=True")
            ema_model.load_state_dict(state["ema"])
        buffer.load_state_dict(state["buffer"])
        set_rng_state(state["rng"])
        step = resumed_from = int(state["step"])
        log.info("pretrain: resumed from %s at step %d", checkpoint, step)

    def save() -> None:
        if rank != 0:
            return
        save_checkpoint(
            {
                "step": step,
                "model": loss.state_dict(),
                "ema": ema_model.state_dict() if ema_model is not None else None,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "buffer": buffer.state_dict(),
                "rng": rng_state(),
                "run": run,
            },
            checkpoint,
        )

    end = steps if stop_after is None else min(steps, int(stop_after))
    window: dict[str, list[float]] = {}
    last: dict[str, float] = {}
    grad_norm = torch.zeros((), device=device)
    t0, start_step = time.perf_counter(), step
    bar = tqdm(total=steps, initial=step, disable=not progress or rank != 0, desc="pretrain", dynamic_ncols=True)
    loss.train()
    while step < end:
        batch = buffer.sample()
        if batch.device != device:
            batch = batch.to(device)
        if data_parallel:
            batch = shard_rows(loss.draw_noise(batch), rank, world)  # this rank's B / W rows, noise drawn for all B
        out = model(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, max_grad_norm if max_grad_norm is not None else float("inf"))
        if not (torch.isfinite(total) and torch.isfinite(grad_norm)):  # stop before the weights are touched
            raise FloatingPointError(
                f"pretrain: non-finite loss or gradient at step {step} ({_scalar_losses(out)}, grad norm "
                f"{float(grad_norm)}); the weights are those of step {step - 1}"
                + (f", the last checkpoint {checkpoint} is kept" if checkpoint is not None else "")
            )
        optimizer.step()
        scheduler.step()
        if ema_model is not None:
            ema_model.update_parameters(loss)
        step += 1
        for k, v in _scalar_losses(out).items():
            window.setdefault(k, []).append(v)
        window.setdefault("grad_norm", []).append(float(grad_norm))
        bar.update(1)
        if step % log_every == 0 or step == end:
            last = {k: sum(v) / len(v) for k, v in window.items()}
            if data_parallel:
                last = mean_over_ranks(last)
            last["lr"] = scheduler.get_last_lr()[0]
            if ema_model is not None:
                last["ema_decay"] = ema_decay(int(ema_model.n_averaged) - 1, power=ema_power)
            window = {}
            if logger is not None and rank == 0:
                for k, v in last.items():
                    logger.log_scalar(k, v, step=step)
            bar.set_postfix({k: f"{v:.4g}" for k, v in last.items() if k.startswith("loss_")})
        if checkpoint is not None and (step % checkpoint_every == 0 or step == end):
            save()
    bar.close()
    if checkpoint is not None and step == start_step and not os.path.exists(checkpoint):
        save()
    if ema_model is not None:
        with torch.no_grad():
            for p, q in zip(loss.parameters(), ema_model.module.parameters()):
                p.copy_(q)
    elapsed = time.perf_counter() - t0
    return {
        "step": step,
        **last,
        "wall_time_s": elapsed,
        "steps_per_s": (step - start_step) / elapsed if elapsed > 0 else float("nan"),
        "resumed_from": resumed_from,
        "stopped": step < steps,
    }
