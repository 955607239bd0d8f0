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

with ``tau`` the expectile (0.5-0.9 in PostBC), ``bar Q`` a Polyak-averaged target (rate ``tau``),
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

The budget in env steps, the evaluation schedule, checkpoints and resume are
:func:`postbc.train.driver.run_finetuning`'s; the checkpoint (the critic, optimizer, target, replay
buffer and the round's batch) is written right after each round's collection, so the following
critic fit resumes bit-exactly (collection after a resume restarts the envs from a reset).

Example:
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
    >>> from postbc.train import FinetuneSchedule
    >>> schedule = FinetuneSchedule(total_steps=32, eval_every=16, eval_episodes=4, progress=False)
    >>> out = finetune_best_of_n(env, actor, loss, schedule, frames_per_batch=16, buffer_size=100, batch_size=8,
    ...                          gamma=0.9, prefit_updates=10, seed=0, eval_env=ContextualBandit(seed=1))
    >>> out["env_steps"], out["updates"], [p["env_steps"] for p in out["curve"]]
    (32, 42, [0, 16, 32])

A prebuilt buffer (e.g. demos offline, :func:`postbc.data.offline_to_online_buffer`) goes in as
``replay_buffer=``; the old form with the caller's own ``Collector``, ``finetune_best_of_n(actor, loss,
collector, replay_buffer, schedule, ...)``, still runs and warns.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from postbc import keys
from postbc.losses.best_of_n import best_of_n_loss, make_best_of_n  # noqa: F401  (their home since the move)
from postbc.modules.best_of_n import LossQEnsemble
from postbc.train.call_forms import old_call_form
from postbc.train.driver import CollectorFinetuner, finetune_collector, run_finetuning, run_on_own_collector
from postbc.train.dsrl_replay import make_replay_buffer
from postbc.train.schedule import FinetuneSchedule, resolve_schedule, split_schedule_keywords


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


class BestOfNFinetuner(CollectorFinetuner):
    """Q-ranked Best-of-N as a :class:`~postbc.train.driver.Finetuner` (see the module docstring).

    One batch is one collector batch (a round); ``train`` adds it to the replay buffer and fits the
    critic with ``utd_ratio`` updates per chunk transition (plus ``prefit_updates`` after the last base
    round). Evaluations: Best-of-1 (the pretrained policy) at env step 0, then Best-of-N.
    """

    name = "best-of-n"
    eval_exploration = ExplorationType.RANDOM  # Best-of-N samples its N candidates at every evaluation

    def __init__(
        self,
        actor,
        loss,
        collector,
        replay_buffer,
        *,
        utd_ratio: float = 1.0,
        base_rounds: int = 1,
        prefit_updates: int = 0,
        lr: float = 3e-4,
        tau: float = 0.005,
        max_grad_norm: float | None = None,
        gamma: float = 0.99,
        shutdown_collector: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        if utd_ratio < 0 or prefit_updates < 0:
            raise ValueError("finetune_best_of_n: utd_ratio and prefit_updates must be >= 0")
        _check_critic(actor, loss)
        if device is not None:  # the critics, their targets and the actor's policy, before the optimizer is built
            loss.to(device)
            actor.to(device)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))
        self.params = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
        self.params += [p for p in loss.value_network_params.values(True, True) if p.requires_grad]
        super().__init__(collector, shutdown_collector=shutdown_collector, device=device)
        self.actor, self.loss, self.replay_buffer = actor, loss, replay_buffer
        self.online = getattr(replay_buffer, "online_buffer", replay_buffer)  # the part that grows and is saved
        self.optimizer = torch.optim.Adam(self.params, lr=lr)
        self.target_updater = SoftUpdate(loss, tau=tau)
        self.utd_ratio, self.base_rounds, self.prefit_updates = float(utd_ratio), int(base_rounds), int(prefit_updates)
        self.max_grad_norm = max_grad_norm
        self.num_samples = actor.num_samples
        self.eval_policy = actor.chunk_policy()
        self.eval_action_steps = actor.action_steps
        self.rounds = 0

    def collect(self):
        self.actor.num_samples = 1 if self.rounds < self.base_rounds else self.num_samples
        return next(self.iterator).reshape(-1)  # (envs * T,) chunk transitions

    def train(self, batch, env_steps: int) -> dict[str, float]:
        self.replay_buffer.extend(batch)
        prefit = self.prefit_updates if self.rounds == self.base_rounds - 1 else 0  # before the first Best-of-N round
        num_updates = int(round(self.utd_ratio * batch.numel())) + prefit
        sums = {"loss_qvalue": 0.0, "loss_value": 0.0}
        for _ in range(num_updates):
            sample = self.to_device(self.replay_buffer.sample())
            loss_q, _ = self.loss.qvalue_loss(sample)
            loss_v, _ = self.loss.value_loss(sample)
            self.optimizer.zero_grad(set_to_none=True)
            (loss_q + loss_v).backward()
            if self.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm)
            self.optimizer.step()
            self.target_updater.step()
            sums["loss_qvalue"] += float(loss_q.detach())
            sums["loss_value"] += float(loss_v.detach())
        self.rounds += 1
        return {"updates": num_updates, **{k: v / num_updates for k, v in sums.items() if num_updates}}

    def evaluation_policy(self, pretrained: bool):
        self.actor.num_samples = 1 if pretrained else self.num_samples  # the base policy = Best-of-1
        return self.eval_policy

    def point_info(self, pretrained: bool) -> dict[str, Any]:
        return {"num_samples": self.actor.num_samples}  # as evaluation_policy set it

    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                "buffer": self.online.state_dict(), "rounds": self.rounds}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.online.load_state_dict(state["buffer"])
        self.rounds = int(state["rounds"])

    def close(self) -> None:
        self.actor.num_samples = self.num_samples
        super().close()


def _finetune_best_of_n_old(actor, loss, collector, replay_buffer, schedule: FinetuneSchedule | None = None, *,
                            eval_env=None, logger=None, **keywords: Any) -> dict[str, Any]:
    """The old form (deprecated): the caller's ``collector`` and ``replay_buffer``, run as they are; ``keywords``
    are :class:`BestOfNFinetuner`'s (``shutdown_collector`` included) and, deprecated, the schedule's fields."""
    schedule_keywords, finetuner_keywords = split_schedule_keywords(keywords)
    schedule = resolve_schedule("finetune_best_of_n", schedule, schedule_keywords, stacklevel=4)
    finetuner = BestOfNFinetuner(actor, loss, collector, replay_buffer, **finetuner_keywords)
    return run_finetuning(finetuner, schedule, eval_env=eval_env, logger=logger)


@old_call_form(
    "finetune_best_of_n", old="actor, loss, collector, replay_buffer, schedule, ...",
    new="env, actor, loss, schedule, frames_per_batch=..., replay_buffer=... or buffer_size=..., batch_size=..., ...",
    legacy=_finetune_best_of_n_old, old_keywords=("collector", "shutdown_collector"),
)  # fmt: skip
def finetune_best_of_n(
    env,
    actor,
    loss,
    schedule: FinetuneSchedule | None = None,
    *,
    frames_per_batch: int = 250,
    replay_buffer=None,
    buffer_size: int | None = None,
    batch_size: int | None = None,
    seed: int | None = None,
    utd_ratio: float = 1.0,
    base_rounds: int = 1,
    prefit_updates: int = 0,
    lr: float = 3e-4,
    tau: float = 0.005,
    max_grad_norm: float | None = None,
    gamma: float = 0.99,
    eval_env=None,
    logger=None,
    device: torch.device | str | None = None,
    **schedule_keywords: Any,
) -> dict[str, Any]:
    """Fit the Best-of-N critic in collect / fit / evaluate rounds on ``env`` (see the module docstring).

    ``finetune_best_of_n(env, actor, loss, schedule, *, frames_per_batch=250, replay_buffer=None,
    buffer_size=None, batch_size=None, seed=None, ...)``, the convention of every finetuner
    (:mod:`postbc.train.call_forms`). It builds its TorchRL ``Collector`` on ``env`` with ``actor`` as policy
    (:func:`~postbc.train.driver.finetune_collector`) and, unless given one, its replay buffer
    (:func:`~postbc.train.dsrl_replay.make_replay_buffer`), then a :class:`BestOfNFinetuner`, and runs it with
    :func:`~postbc.train.driver.run_finetuning`. The old form ``finetune_best_of_n(actor, loss, collector,
    replay_buffer, schedule, ...)`` (with ``shutdown_collector=``) still runs, with a ``DeprecationWarning``.

    Args:
        env: the env the rounds collect in, ending in :class:`~postbc.transforms.ExecuteChunk` (unbatched or
            batched, e.g. a ``SerialEnv`` of chunk envs), or a callable returning it (what ``Collector`` takes).
        actor: a :class:`~postbc.modules.best_of_n.BestOfNActor` (the collector's policy).
        loss: ``IQLLoss(actor.policy, q_template, value_net, num_qvalue_nets=K, expectile=...)``, with
            ``actor.qvalue = LossQEnsemble(loss)`` (or ``K = 1`` and ``q_template = actor.qvalue``).
        schedule: the budget, evaluation points, checkpoints, resume and progress
            (:class:`~postbc.train.FinetuneSchedule`; the budget counts the base rounds' steps), run by
            :func:`~postbc.train.driver.run_finetuning`.
        frames_per_batch: chunk transitions per round (the ``Collector``'s, all envs of a batched env together).
        replay_buffer: a prebuilt TensorDict replay buffer with a ``batch_size``, or an
            ``OfflineToOnlineReplayBuffer`` (demos offline; :func:`postbc.data.offline_to_online_buffer`); every
            round's data is added (online). ``None``: ``make_replay_buffer(buffer_size, batch_size, seed=seed)``
            (on the CPU; its samples are moved to ``device``).
        buffer_size: the capacity of the buffer it builds (default 1_000_000); not with ``replay_buffer``.
        batch_size: the critic's minibatch from the buffer it builds (default 256); not with ``replay_buffer``.
        seed: ``torch.manual_seed(seed)``, then ``env.set_seed(seed)`` and the built buffer's sampler generator;
            ``None``: nothing is seeded here (the env stays as it was seeded; the buffer samples from torch's
            global generator), the recipe's choice.
        utd_ratio: critic gradient steps per collected chunk transition (update-to-data ratio).
        base_rounds: the first rounds collect with the base policy (N = 1).
        prefit_updates: extra critic updates after the last base round, before any Best-of-N decision.
        lr: the Adam learning rate of Q and V.
        tau: the Polyak rate of the target Q (TorchRL's ``SoftUpdate(tau=...)``).
        max_grad_norm: gradient clipping (``None``: off).
        gamma: per-base-step discount (``gamma ** h`` per chunk); must match the ExecuteChunk env's.
        eval_env: unbatched env on held-out configurations without ExecuteChunk (``evaluate`` adds it).
        logger: a TorchRL logger (``log_scalar``, see :func:`~postbc.train.driver.run_finetuning`).
        device: where the critics (``loss``) and the actor live and train (both moved there); the collector runs
            the actor there (``policy_device=device``; the env stays on the CPU) and the replay buffer's samples
            are moved there. ``None``: where the modules already are.
        **schedule_keywords: deprecated: the schedule's fields as keywords (``total_steps=...``), the form
            before :class:`~postbc.train.FinetuneSchedule`; they warn and build one.

    Returns:
        :func:`~postbc.train.driver.run_finetuning`'s dict; its points also carry "num_samples".
    """
    schedule = resolve_schedule("finetune_best_of_n", schedule, schedule_keywords, stacklevel=4)
    if replay_buffer is not None and (buffer_size is not None or batch_size is not None):
        raise TypeError("finetune_best_of_n: give replay_buffer= or buffer_size= / batch_size= (for the buffer it "
                        "builds), not both")  # fmt: skip
    _check_critic(actor, loss)  # before anything is built
    if seed is not None:
        torch.manual_seed(seed)
    if replay_buffer is None:
        replay_buffer = make_replay_buffer(1_000_000 if buffer_size is None else buffer_size,
                                           256 if batch_size is None else batch_size, seed=seed)  # fmt: skip
    collector = finetune_collector(env, actor, frames_per_batch, seed=seed, device=device)
    return run_on_own_collector(
        lambda own: BestOfNFinetuner(
            actor, loss, own, replay_buffer, utd_ratio=utd_ratio, base_rounds=base_rounds,
            prefit_updates=prefit_updates, lr=lr, tau=tau, max_grad_norm=max_grad_norm, gamma=gamma, device=device,
        ),
        collector, schedule, eval_env=eval_env, logger=logger,
    )  # fmt: skip
