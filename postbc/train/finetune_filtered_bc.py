"""Success-filtered behaviour cloning: finetune a GBC policy on its own successful episodes.

Each round rolls the current policy out (sampled) for ``episodes_per_round`` episodes on the
finetuning configurations, keeps the episodes that succeed (up to their first success), adds them to
the demonstrations, and continues training the policy with its own BC loss on demos + kept episodes for
``updates_per_round`` steps (:func:`postbc.train.pretrain`: AdamW, warm-up + cosine, EMA). Rounds
without a new success skip the update.

This is reward-weighted regression (Peters & Schaal 2007, "Reinforcement learning by reward-weighted
regression for operational space control") with the binary episode return of a sparse-success task
as the weight: the EM step of maximizing ``E[success]`` over the policy's own samples, with a
generative policy as the M-step's model (DPPO's paper, Ren et al. 2024, runs the diffusion version,
DRWR, as a baseline). No critic is learned, so nothing here depends on the value estimates that
limit the Q-based finetuners on sparse, long-horizon tasks; what it needs is that the policy's own
samples succeed sometimes on the configurations it is to learn (its coverage).

The budget, the evaluation schedule (every point samples the policy, as the first does), atomic
checkpoints and resume are :func:`postbc.train.driver.run_finetuning`'s; a checkpoint holds the policy,
the kept episodes and the pending round's rollouts.

Example (the contextual bandit: one-step episodes, a policy that succeeds one time in five):
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.losses import DiffusionLoss
    >>> from postbc.modules import DiffusionPolicy
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    >>> env = ContextualBandit(configs=range(1000, 2000))
    >>> from postbc.train import FinetuneSchedule
    >>> schedule = FinetuneSchedule(total_steps=64, eval_episodes=8, progress=False)
    >>> out = finetune_filtered_bc(env, DiffusionLoss(policy), schedule, episodes_per_round=32,
    ...                            updates_per_round=5, eval_env=ContextualBandit(configs=range(5000, 5100)))
    >>> [p["env_steps"] for p in out["curve"]], out["iterations"]
    ([0, 64], 2)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from postbc import keys
from postbc.data.buffers import demo_buffer
from postbc.devices import OnDevice, as_device
from postbc.modules.chunk_queue import ChunkQueueActor
from postbc.train.call_forms import old_call_form
from postbc.train.driver import Finetuner, run_finetuning
from postbc.train.pretrain import pretrain
from postbc.train.schedule import FinetuneSchedule, resolve_schedule

STEP_KEYS = (keys.OBSERVATION, keys.ACTION, keys.EPISODE)  # what a kept episode contributes to the BC data


def successful_prefix(episode: TensorDictBase) -> TensorDictBase | None:
    """An episode's steps up to and including its first success, or None if it never succeeds.

    >>> ep = TensorDict({"observation": torch.arange(4.).unsqueeze(-1),
    ...                  ("next", "success"): torch.tensor([[False], [True], [True], [False]])}, batch_size=[4])
    >>> successful_prefix(ep)["observation"].flatten().tolist()
    [0.0, 1.0]
    >>> successful_prefix(ep[:1]) is None
    True
    """
    success = episode.get((keys.NEXT, keys.SUCCESS), None)
    if success is None:
        raise KeyError(f"filtered BC: the env's rollouts have no ('next', 'success'); keys: {list(episode.keys(True))}")
    hits = torch.nonzero(success.reshape(-1)).flatten()  # (n_hits,) steps whose transition succeeds
    return None if hits.numel() == 0 else episode[: int(hits[0]) + 1]


class FilteredBCFinetuner(Finetuner):
    """Success-filtered BC as a :class:`~postbc.train.driver.Finetuner` (see the module docstring).

    Args:
        loss: the policy's BC loss (e.g. :class:`~postbc.losses.DiffusionLoss`) reading ``"action"`` chunks;
            its policy is what is rolled out and finetuned.
        env: the unbatched base env of the finetuning configurations (one action per step), reporting
            ``("next", "success")``; an :class:`~torchrl.envs.InitTracker` is added if it has none.
        demos: flat step-level demonstrations with an ``"episode"`` column (kept in every round's data), or
            ``None`` to learn from the kept episodes alone.
        episodes_per_round: rollouts per round (the round's env steps count toward the budget).
        updates_per_round: BC updates after a round that kept at least one new episode.
        batch_size: the BC updates' minibatch.
        lr: the BC updates' AdamW peak learning rate (warm-up + cosine per round, EMA).
        action_steps: actions executed per chunk (default: the whole chunk ``H``).
        rollout_policy: the chunk policy the rounds roll out, writing ``"action"`` ``[*B, H, A]`` (default: the
            finetuned policy itself); e.g. a deployment wrapper around the same policy
            (``BestOfNActor(policy, WorldModelScore(model), N).chunk_policy()``, GPC-RANK), so that what the
            wrapper solves is what the policy learns, and the wrapper follows the policy as it trains.
        exploration_std: std of Gaussian noise on every executed action during the rounds (TorchRL's
            ``AdditiveGaussianModule``, clipped to the env's action box); a kept episode keeps the actions
            that were executed. 0: the policy's own samples only.
        max_episode_steps: guard for envs without a step limit.
        seed: seeds each round's replay buffer (``seed + round``).
        device: where the policy (``loss`` and ``rollout_policy``, moved there) rolls out and trains; the env,
            the demos and the kept episodes stay on the CPU (:class:`~postbc.devices.OnDevice` at the policy;
            :func:`~postbc.train.pretrain` moves each batch). ``None``: where the loss already is.
    """

    name = "filtered_bc"
    eval_exploration = ExplorationType.RANDOM  # the finetuned policy is a sampler; every point samples it

    def __init__(
        self,
        loss,
        env,
        demos: TensorDictBase | None = None,
        *,
        episodes_per_round: int = 20,
        updates_per_round: int = 500,
        batch_size: int = 256,
        lr: float = 1e-4,
        action_steps: int | None = None,
        rollout_policy=None,
        exploration_std: float = 0.0,
        max_episode_steps: int = 10_000,
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if exploration_std < 0:
            raise ValueError(f"filtered BC: exploration_std must be >= 0, got {exploration_std}")
        if episodes_per_round < 1 or updates_per_round < 1 or batch_size < 1:
            raise ValueError("filtered BC: episodes_per_round, updates_per_round and batch_size must be >= 1")
        self.device = as_device(device)
        if self.device is not None:
            loss.to(self.device)
        self.loss, self.policy = loss, loss.policy
        horizon = int(self.policy.horizon)
        self.action_steps = horizon if action_steps is None else int(action_steps)
        if not 1 <= self.action_steps <= horizon:
            raise ValueError(f"filtered BC: action_steps must be in [1, {horizon}] (the policy's horizon), "
                             f"got {action_steps}")  # fmt: skip
        if "is_init" not in env.observation_spec.keys():
            env = TransformedEnv(env, InitTracker())
        self.env = env
        chunks = self.policy if rollout_policy is None else rollout_policy
        if self.device is not None:  # the env's data crosses to the policy's device and the chunk comes back
            chunks = OnDevice(chunks.to(self.device), self.device)
        self.actor = ChunkQueueActor(chunks, n_steps=horizon, replan_interval=self.action_steps,
                                     action_keys=[keys.ACTION])  # fmt: skip
        if exploration_std > 0:
            noise = AdditiveGaussianModule(env.action_spec, sigma_init=exploration_std, sigma_end=exploration_std,
                                           safe=True)  # fmt: skip
            self.actor = TensorDictSequential(self.actor, noise)
        if demos is not None:
            missing = [k for k in STEP_KEYS if k not in demos.keys()]
            if missing:
                raise KeyError(f"filtered BC: demos lack {missing} (they need {list(STEP_KEYS)})")
            demos = demos.select(*STEP_KEYS).clone()
        self.demos = demos
        self.kept: TensorDict | None = None  # the successful episodes so far, STEP_KEYS with fresh episode ids
        self.episodes_per_round, self.updates_per_round = int(episodes_per_round), int(updates_per_round)
        self.batch_size, self.lr, self.max_episode_steps = int(batch_size), float(lr), int(max_episode_steps)
        self.seed, self.rounds = int(seed), 0
        self.eval_action_steps = self.action_steps

    def collect(self) -> TensorDictBase:
        """``episodes_per_round`` sampled episodes, step rows concatenated, ``"episode"`` 0..n-1 within the round."""
        episodes = []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for i in range(self.episodes_per_round):
                ep = self.env.rollout(self.max_episode_steps, self.actor, break_when_any_done=True)
                ep.set(keys.EPISODE, torch.full(ep.shape, i, dtype=torch.int64))
                episodes.append(ep.exclude(*[k for k in ep.keys() if k.startswith("_")]))  # no actor caches
        return torch.cat(episodes)  # (steps of the round,)

    def _next_episode_id(self) -> int:
        ids = [t.get(keys.EPISODE).max() for t in (self.demos, self.kept) if t is not None and t.shape[0]]
        return int(max(ids)) + 1 if ids else 0

    def train(self, batch: TensorDictBase, env_steps: int) -> dict[str, float]:
        lengths = torch.unique_consecutive(batch.get(keys.EPISODE), return_counts=True)[1]  # (episodes,) contiguous
        prefixes = (successful_prefix(ep) for ep in batch.split(lengths.tolist()))
        new = [p.select(*STEP_KEYS).clone() for p in prefixes if p is not None]
        self.rounds += 1
        if not new:  # the round's success rate is the driver's train_success_rate
            return {"updates": 0}
        first = self._next_episode_id()
        for j, ep in enumerate(new):
            ep.set(keys.EPISODE, torch.full(ep.shape, first + j, dtype=torch.int64))
        self.kept = torch.cat(([self.kept] if self.kept is not None else []) + new)
        data = torch.cat([self.demos, self.kept]) if self.demos is not None else self.kept
        buffer = demo_buffer(data, batch_size=self.batch_size, horizon=int(self.policy.horizon),
                             seed=self.seed + self.rounds)  # fmt: skip
        out = pretrain(self.loss, buffer, steps=self.updates_per_round, lr=self.lr, progress=False, device=self.device)
        self.policy.eval()
        return {"updates": self.updates_per_round, **{k: v for k, v in out.items() if k.startswith("loss_")}}

    @property
    def kept_episodes(self) -> int:
        """How many successful episodes the policy has learned from so far."""
        return 0 if self.kept is None else int(torch.unique_consecutive(self.kept.get(keys.EPISODE)).numel())

    def point_info(self, pretrained: bool) -> dict[str, Any]:
        return {"kept_episodes": self.kept_episodes}

    def evaluation_policy(self, pretrained: bool):
        return self.policy

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "kept": self.kept, "rounds": self.rounds}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.kept, self.rounds = state["kept"], int(state["rounds"])


def _finetune_filtered_bc_old(loss, env, demos: TensorDictBase | None = None,
                              schedule: FinetuneSchedule | None = None, **keywords: Any) -> dict[str, Any]:
    """The old form (deprecated): the loss before the env, the demos third."""
    return finetune_filtered_bc.__wrapped__(env, loss, schedule, demos=demos, **keywords)


@old_call_form("finetune_filtered_bc", old="loss, env, demos, schedule, ...",
               new="env, loss, schedule, demos=..., ...", legacy=_finetune_filtered_bc_old)  # fmt: skip
def finetune_filtered_bc(
    env,
    loss,
    schedule: FinetuneSchedule | None = None,
    *,
    demos: TensorDictBase | None = None,
    episodes_per_round: int = 20,
    updates_per_round: int = 500,
    batch_size: int = 256,
    lr: float = 1e-4,
    action_steps: int | None = None,
    rollout_policy=None,
    exploration_std: float = 0.0,
    max_episode_steps: int = 10_000,
    seed: int = 0,
    eval_env=None,
    logger=None,
    device: torch.device | str | None = None,
    **schedule_keywords: Any,
) -> dict[str, Any]:
    """Finetune ``loss.policy`` by success-filtered BC on ``env`` for ``schedule.total_steps`` base-env steps.

    ``finetune_filtered_bc(env, loss, schedule, *, demos=None, ...)``, the convention of every finetuner
    (:mod:`postbc.train.call_forms`): ``env`` the unbatched base env it rolls whole episodes out in
    (``env.rollout``, not a ``Collector``: a round is whole episodes), ``loss`` the policy's BC loss, ``schedule``
    a :class:`~postbc.train.FinetuneSchedule`. Builds a :class:`FilteredBCFinetuner` (the other keywords are its
    arguments) and runs it with :func:`~postbc.train.driver.run_finetuning`, with ``eval_env`` and ``logger``
    (the deprecated ``**schedule_keywords``: the schedule's fields as keywords, which warn and build one).
    Returns run_finetuning's dict. ``checkpoint_every=1`` writes the checkpoint after every round's rollouts.
    The old form ``finetune_filtered_bc(loss, env, demos, schedule, ...)`` still runs, with a
    ``DeprecationWarning``.

    ``device``: where the policy (``loss``, moved there) rolls out and trains; the env stays on the CPU (the
    rollouts cross over at the policy, :class:`~postbc.devices.OnDevice`) and so do the demos and kept
    episodes (each update's batch is moved, :func:`~postbc.train.pretrain`'s ``device``). ``None``: where the
    loss already is.
    """
    schedule = resolve_schedule("finetune_filtered_bc", schedule, schedule_keywords, stacklevel=4)
    finetuner = FilteredBCFinetuner(
        loss, env, demos, episodes_per_round=episodes_per_round, updates_per_round=updates_per_round,
        batch_size=batch_size, lr=lr, action_steps=action_steps, rollout_policy=rollout_policy,
        exploration_std=exploration_std,
        max_episode_steps=max_episode_steps, seed=seed, device=device,
    )  # fmt: skip
    return run_finetuning(finetuner, schedule, eval_env=eval_env, logger=logger)
