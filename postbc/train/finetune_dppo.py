"""The DPPO finetuning loop: collect chunks on-policy, GAE with ``gamma ** h``, PPO epochs, evaluate.

Each iteration takes one batch from a TorchRL ``Collector`` whose env ends in
:class:`~postbc.transforms.ExecuteChunk` (one transition = one executed chunk of ``h`` base steps),
computes advantages once with the loss's GAE (``gamma ** executed_steps`` discounting, see
:mod:`postbc.losses.dppo`), runs ``num_epochs`` passes of shuffled minibatches of
``loss_objective + loss_critic`` (Adam, separate actor/critic learning rates, gradient clipping) and
evaluates the deterministic chain (DDIM ``eta = 0``) on held-out configurations; the first point is
the pretrained policy itself, sampled.

The budget in base-env steps (``sum(("next", "executed_steps"))``), the evaluation schedule,
checkpoints and resume are :func:`postbc.train.driver.run_finetuning`'s. A checkpoint is written
right after a batch is collected (before its updates) and holds *that batch* with the model and
optimizer, so resuming replays the pending update on the same data from the same state: the next
update is bit-identical to the uninterrupted run's. Envs cannot be snapshotted, so collection after
a resume restarts the collector's envs from a reset (statistically, not bitwise, the same run).

Example:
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
    >>> from postbc.train import FinetuneSchedule
    >>> schedule = FinetuneSchedule(total_steps=32, eval_every=16, eval_episodes=4, progress=False)
    >>> out = finetune_dppo(env, DPPOLoss(actor, critic), schedule, frames_per_batch=16, gamma=0.9,
    ...                     minibatch_size=8, seed=0, eval_env=ContextualBandit(seed=1))
    >>> out["env_steps"], [p["env_steps"] for p in out["curve"]]
    (32, [0, 16, 32])

The old form with the caller's own ``Collector``, ``finetune_dppo(loss, collector, schedule, ...)``, still
runs and warns.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.objectives.utils import ValueEstimators

from postbc import keys
from postbc.train.call_forms import old_call_form
from postbc.train.driver import CollectorFinetuner, finetune_collector, run_finetuning, run_on_own_collector
from postbc.train.schedule import FinetuneSchedule, resolve_schedule, split_schedule_keywords


class DPPOFinetuner(CollectorFinetuner):
    """DPPO (or stock PPO) as a :class:`~postbc.train.driver.Finetuner` (see the module docstring).

    One batch is one collector batch with GAE computed along its time dimension; ``train`` runs
    ``num_epochs`` passes of minibatches on it (the critic alone during the first
    ``critic_warmup_batches``). Evaluations: the pretrained policy (``actor.policy``, sampled) at
    env step 0, then ``eval_policy`` (default: the deterministic chain).
    """

    name = "dppo"

    def __init__(
        self,
        loss,
        collector,
        *,
        num_epochs: int = 5,
        minibatch_size: int = 256,
        critic_warmup_batches: int = 0,
        actor_lr: float = 1e-4,
        critic_lr: float = 1e-3,
        max_grad_norm: float | None = 1.0,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        eval_policy=None,
        shutdown_collector: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        if num_epochs < 1 or minibatch_size < 1 or critic_warmup_batches < 0:
            raise ValueError("finetune_dppo: num_epochs and minibatch_size must be >= 1, critic_warmup_batches >= 0")
        super().__init__(collector, shutdown_collector=shutdown_collector, device=device)
        if self.device is not None:  # the actor (its chain) and the critic with it, before the optimizer is built
            loss.to(self.device)
        self.loss = loss
        self.actor, critic = loss.actor_network, loss.critic_network
        loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
        if getattr(loss, "executed_steps_key", None) is None:  # stock ClipPPOLoss: set the chunk discount here
            loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))
        self.actor_params = [p for p in self.actor.parameters() if p.requires_grad]
        self.critic_params = [p for p in critic.parameters() if p.requires_grad]
        if not self.actor_params:
            raise ValueError("finetune_dppo: the actor has no trainable parameters")
        self.optimizer = torch.optim.Adam([{"params": self.actor_params, "lr": actor_lr},
                                           {"params": self.critic_params, "lr": critic_lr}])  # fmt: skip
        self.num_epochs, self.minibatch_size = int(num_epochs), int(minibatch_size)
        self.critic_warmup_batches, self.max_grad_norm = int(critic_warmup_batches), max_grad_norm
        self.eval_policy = eval_policy if eval_policy is not None else self.actor.chunk_policy(deterministic=True)
        self.eval_action_steps = getattr(self.actor, "action_steps", None)
        self.batches = 0

    def collect(self):
        batch = self.to_device(next(self.iterator))
        with torch.no_grad():
            self.loss.value_estimator(batch)  # advantage, value_target (*B, T, 1) with gamma ** h
        return batch.reshape(-1)  # (envs * T,) chunk transitions, after GAE ran along T

    def train(self, batch, env_steps: int) -> dict[str, float]:
        warmup = self.batches < self.critic_warmup_batches  # the critic alone during its warm-up
        sums: dict[str, float] = {}
        n, count = batch.shape[0], 0
        for _ in range(self.num_epochs):
            for idx in torch.randperm(n).split(self.minibatch_size):
                out = self.loss(batch[idx])
                if warmup and "loss_critic" not in out:
                    raise ValueError("finetune_dppo: critic_warmup_batches needs a loss with a critic term")
                total = out.get("loss_critic", 0.0) + (0.0 if warmup else out["loss_objective"])
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                if self.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(self.actor_params, self.max_grad_norm)
                    torch.nn.utils.clip_grad_norm_(self.critic_params, self.max_grad_norm)
                self.optimizer.step()
                count += 1
                for k, v in out.items():
                    if torch.is_tensor(v) and v.numel() == 1:
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
        self.collector.update_policy_weights_()
        self.batches += 1
        return {"updates": count, **{k: v / count for k, v in sums.items()}}

    def evaluation_policy(self, pretrained: bool):
        return self.actor.policy if pretrained and hasattr(self.actor, "policy") else self.eval_policy

    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "batches": self.batches}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.batches = int(state["batches"])


def _finetune_dppo_old(loss, collector, schedule: FinetuneSchedule | None = None, *, eval_env=None, logger=None,
                       **keywords: Any) -> dict[str, Any]:
    """The old form (deprecated): the caller's ``collector``, run as it is; ``keywords`` are
    :class:`DPPOFinetuner`'s (``shutdown_collector`` included) and, deprecated, the schedule's fields."""
    schedule_keywords, finetuner_keywords = split_schedule_keywords(keywords)
    schedule = resolve_schedule("finetune_dppo", schedule, schedule_keywords, stacklevel=4)
    return run_finetuning(DPPOFinetuner(loss, collector, **finetuner_keywords), schedule, eval_env=eval_env,
                          logger=logger)  # fmt: skip


@old_call_form(
    "finetune_dppo", old="loss, collector, schedule, ...", new="env, loss, schedule, frames_per_batch=..., ...",
    legacy=_finetune_dppo_old, old_keywords=("collector", "shutdown_collector"),
)  # fmt: skip
def finetune_dppo(
    env,
    loss,
    schedule: FinetuneSchedule | None = None,
    *,
    frames_per_batch: int = 250,
    seed: int | None = None,
    num_epochs: int = 5,
    minibatch_size: int = 256,
    critic_warmup_batches: int = 0,
    actor_lr: float = 1e-4,
    critic_lr: float = 1e-3,
    max_grad_norm: float | None = 1.0,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    eval_env=None,
    eval_policy=None,
    logger=None,
    device: torch.device | str | None = None,
    **schedule_keywords: Any,
) -> dict[str, Any]:
    """Finetune ``loss.actor_network`` (a DiffusionChainActor) with DPPO (or stock PPO) on ``env``.

    ``finetune_dppo(env, loss, schedule, *, frames_per_batch=250, seed=None, ...)``, the convention of every
    finetuner (:mod:`postbc.train.call_forms`). It builds its TorchRL ``Collector`` on ``env`` with
    ``loss.actor_network`` as policy (:func:`~postbc.train.driver.finetune_collector`), then a
    :class:`DPPOFinetuner`, and runs it with :func:`~postbc.train.driver.run_finetuning`. The old form
    ``finetune_dppo(loss, collector, schedule, ...)`` (with ``shutdown_collector=``) still runs, with a
    ``DeprecationWarning``.

    Args:
        env: the env the batches are collected in, ending in :class:`~postbc.transforms.ExecuteChunk`
            (unbatched or batched), or a callable returning it (what ``Collector`` takes).
        loss: a :class:`~postbc.losses.dppo.DPPOLoss` (or a stock ``ClipPPOLoss`` on a ``per_step=False``
            actor: the single-ratio baseline); its actor (``loss.actor_network``, the collector's policy) and
            its trainable parameters get ``actor_lr``, the critic's ``critic_lr``.
        schedule: the budget, evaluation points, checkpoints, resume and progress
            (:class:`~postbc.train.FinetuneSchedule`), run by :func:`~postbc.train.driver.run_finetuning`.
        frames_per_batch: chunk transitions per on-policy batch (the ``Collector``'s, all envs of a batched env
            together).
        seed: ``torch.manual_seed(seed)``, then ``env.set_seed(seed)``; ``None``: nothing is seeded here (the env
            stays as it was seeded), the recipe's choice.
        num_epochs: PPO passes over each batch.
        minibatch_size: the minibatch size of those passes.
        critic_warmup_batches: the first batches train the critic only (``loss_critic``; the actor and
            its chain stay the pretrained policy), so the first policy update uses advantages from a
            critic fit to the policy's returns (DPPO's ``n_critic_warmup_itr``). Their env steps count.
        actor_lr: the actor's Adam learning rate.
        critic_lr: the critic's Adam learning rate.
        max_grad_norm: gradient clipping (``None``: off).
        gamma: GAE's discount per base step (``gamma ** h`` per chunk); it must match the ExecuteChunk
            env's in-chunk discount.
        lmbda: GAE's lambda per decision.
        eval_env: unbatched env on held-out configurations (no ExecuteChunk: ``evaluate`` adds it);
            ``None`` skips evaluation.
        eval_policy: policy evaluated after the first point (default ``actor.chunk_policy(deterministic=True)``).
        logger: a TorchRL logger (``log_scalar``, see :func:`~postbc.train.driver.run_finetuning`).
        device: where the actor, the critic and the updates live (``loss.to(device)``; every batch is moved
            there before GAE); the collector runs the actor there (``policy_device=device``; the env stays on
            the CPU). ``None``: where the loss already is.
        **schedule_keywords: deprecated: the schedule's fields as keywords (``total_steps=...``), the form
            before :class:`~postbc.train.FinetuneSchedule`; they warn and build one.

    Returns:
        :func:`~postbc.train.driver.run_finetuning`'s dict.
    """
    schedule = resolve_schedule("finetune_dppo", schedule, schedule_keywords, stacklevel=4)
    if seed is not None:
        torch.manual_seed(seed)
    collector = finetune_collector(env, loss.actor_network, frames_per_batch, seed=seed, device=device)
    return run_on_own_collector(
        lambda own: DPPOFinetuner(
            loss, own, num_epochs=num_epochs, minibatch_size=minibatch_size,
            critic_warmup_batches=critic_warmup_batches, actor_lr=actor_lr, critic_lr=critic_lr,
            max_grad_norm=max_grad_norm, gamma=gamma, lmbda=lmbda, eval_policy=eval_policy, device=device,
        ),
        collector, schedule, eval_env=eval_env, logger=logger,
    )  # fmt: skip
