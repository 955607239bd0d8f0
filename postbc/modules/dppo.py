"""The DPPO view of a diffusion policy: its stochastic denoising chain as a per-step distribution.

DPPO (Ren et al., ICLR 2025) treats each reverse step of a diffusion policy as an action of an inner
MDP. With ``K`` reverse steps ``x_K -> x_{K-1} -> ... -> x_0`` (DDPM, or DDIM with ``eta = 1``) the
policy of step ``k`` is Gaussian,

.. math::

    \\pi_\\theta(x_{k-1} \\mid x_k, s) = \\mathcal{N}\\big(x_{k-1};\\ \\mu_\\theta(x_k, k, s),\\
    \\max(\\sigma_k, \\sigma_{\\min})^2 I\\big),

with ``mu`` the DDPM posterior mean (or the DDIM mean) of the network's ``eps_theta`` prediction and
``sigma_k`` the schedule's std, floored at ``min_std`` (0.1, DPPO's exploration floor; it also makes
the last, otherwise deterministic step a proper Gaussian). Only the last ``K'`` (``finetune_steps``)
reverse steps are finetuned, on a deep copy of the denoiser; the first ``K - K'`` steps run the frozen
original network. The per-step log-probability that the PPO ratio uses is

.. math::

    \\ell_k = \\frac{1}{h A} \\sum_{i < h} \\sum_{a < A}
    \\operatorname{clip}\\big(\\log \\mathcal{N}(x_{k-1}^{i,a};\\ \\mu_k^{i,a}, \\sigma_k^2),\\ -5,\\ 2\\big)

over the ``h`` *executed* actions of the ``H``-action chunk (the unexecuted tail does not affect the
env, so it does not enter the ratio), for ``k`` = the ``K'`` finetuned steps: the actor writes these
``[*B, K']`` as "step_log_prob", which :class:`~postbc.losses.dppo.DPPOLoss` reads (one ratio per env
sample and step). What a stock loss sees, "action_log_prob" and ``get_dist(td).log_prob(chain)``, is
their mean over the steps, ``[*B]`` (``per_step=False``, the default): one ratio per env sample, so
:class:`~torchrl.objectives.ClipPPOLoss` with its default arguments trains the chain (a "plain PPO on
the chain" baseline) and reports scalar statistics on a flat batch. ``per_step=True`` makes it
``[*B, K']``: TorchRL then broadcasts the advantage over the steps (a per-token objective) and its
``ESS`` is one per step, ``[K']``.

The entropy a PPO entropy bonus reads, ``ChainDistribution.entropy()``, is that of the same Gaussians
on the same scale as the log-prob (averaged over the executed dims, per step or over the steps),
``1/2 log(2 pi e) + mean log sigma``: it is fixed by the schedule and ``min_std`` (no gradient), so the
bonus does not change the update; exploration is set by ``min_std``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import DiffusionPolicy
    >>> policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=4)
    >>> actor = DiffusionChainActor(policy, finetune_steps=2, action_steps=3)
    >>> td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
    >>> td["action"].shape, td["chain"].shape, td["action_log_prob"].shape, td["step_log_prob"].shape
    (torch.Size([5, 6]), torch.Size([5, 3, 4, 2]), torch.Size([5]), torch.Size([5, 2]))
    >>> lp = actor.get_dist(td).log_prob(td["chain"])
    >>> bool(torch.allclose(lp, td["action_log_prob"], atol=1e-5))
    True

    Stock TorchRL PPO with its default arguments, on a flat batch:

    >>> from torchrl.modules import MLP, ValueOperator
    >>> from torchrl.objectives import ClipPPOLoss
    >>> critic = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[16]), in_keys=["observation"])
    >>> td["advantage"], td["value_target"] = torch.randn(5, 1), torch.randn(5, 1)
    >>> out = ClipPPOLoss(actor, critic)(td)
    >>> sorted(k for k, v in out.items() if v.numel() != 1)   # every statistic a scalar
    []
"""

from __future__ import annotations

import copy
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type

from postbc import keys
from postbc.data.chunks import flatten_chunk
from postbc.modules.base import acting_deterministically

SAMPLERS = ("ddim", "ddpm")

CHAIN = "chain"
ACTION_LOG_PROB = "action_log_prob"
STEP_LOG_PROB = "step_log_prob"
ACTION_CHUNK = "action_chunk"
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


class ChainDistribution:
    """Gaussian reverse steps of a denoising chain; ``log_prob(chain)`` per step or their mean.

    Args:
        means: ``[*B, K', H, A]`` mean of each finetuned reverse step.
        stds: ``[*B, K', H, A]`` (floored) std of each finetuned reverse step.
        action_steps: ``h``, the executed actions; only ``[..., :h, :]`` enters the log-prob.
        log_prob_clamp: ``(low, high)`` clamp of every per-element Gaussian log-density.
        per_step: ``log_prob`` returns ``[*B, K']`` (True) or the mean over the steps ``[*B]`` (False).
        start: ``[*B, H, A]``, the state the first finetuned step starts from (``x_{K'}``); only
            :meth:`sample` uses it (zeros if not given).

    ``log_prob(chain)`` takes ``chain`` ``[*B, K'+1, H, A]`` = ``(x_{K'}, ..., x_0)`` of the finetuned
    steps. What TorchRL's ``ClipPPOLoss`` asks of a distribution: ``log_prob``, ``has_rsample``
    (False: the chain is scored, never reparameterized), :meth:`entropy` (closed form) and
    :meth:`sample` (each step drawn from its Gaussian given the stored states).

    >>> dist = ChainDistribution(torch.zeros(2, 3, 4, 1), torch.ones(2, 3, 4, 1), action_steps=2)
    >>> dist.log_prob(torch.zeros(2, 4, 4, 1)).shape, dist.entropy().shape, dist.sample((5,)).shape
    (torch.Size([2, 3]), torch.Size([2, 3]), torch.Size([5, 2, 4, 4, 1]))
    >>> round(float(dist.entropy()[0, 0]), 4)   # 1/2 log(2 pi e) for sigma = 1
    1.4189
    """

    has_rsample = False

    def __init__(
        self,
        means: torch.Tensor,
        stds: torch.Tensor,
        *,
        action_steps: int,
        log_prob_clamp: tuple[float, float] = (-5.0, 2.0),
        per_step: bool = True,
        start: torch.Tensor | None = None,
    ) -> None:
        self.means, self.stds = means, stds
        self.action_steps = int(action_steps)
        self.log_prob_clamp = log_prob_clamp
        self.per_step = per_step
        self.start = start

    @property
    def batch_shape(self) -> torch.Size:
        """``*B``: one distribution per env sample."""
        return self.means.shape[:-3]

    def _reduce(self, per_step: torch.Tensor) -> torch.Tensor:
        return per_step if self.per_step else per_step.mean(-1)

    def log_prob_per_step(self, chain: torch.Tensor) -> torch.Tensor:
        """``[*B, K']``: clamped per-element Gaussian log-densities averaged over the executed dims."""
        if chain.shape[-3] != self.means.shape[-3] + 1 or chain.shape[-2:] != self.means.shape[-2:]:
            raise ValueError(
                f"ChainDistribution: chain has shape {tuple(chain.shape)}, expected [*B, {self.means.shape[-3] + 1}, "
                f"{self.means.shape[-2]}, {self.means.shape[-1]}] (the K'+1 states of the finetuned steps)"
            )
        h = self.action_steps
        x_next = chain[..., 1:, :h, :]  # (*B, K', h, A)
        mean, std = self.means[..., :h, :], self.stds[..., :h, :]
        lp = -((x_next - mean) ** 2) / (2 * std**2) - std.log() - HALF_LOG_2PI
        return lp.clamp(*self.log_prob_clamp).mean((-2, -1))  # (*B, K')

    def log_prob(self, chain: torch.Tensor) -> torch.Tensor:
        """``[*B, K']`` (``per_step``) or ``[*B]`` (mean over the finetuned steps)."""
        return self._reduce(self.log_prob_per_step(chain))

    def entropy_per_step(self) -> torch.Tensor:
        """``[*B, K']``: each step's Gaussian entropy per executed element, ``1/2 log(2 pi e) + mean log sigma``.

        The negative expected :meth:`log_prob_per_step` of a :meth:`sample` when the clamp does not bite.
        """
        return 0.5 + HALF_LOG_2PI + self.stds[..., : self.action_steps, :].log().mean((-2, -1))

    def entropy(self) -> torch.Tensor:
        """``[*B, K']`` (``per_step``) or ``[*B]``: the entropy on the scale of :meth:`log_prob`."""
        return self._reduce(self.entropy_per_step())

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        """A chain ``[*S, *B, K'+1, H, A]``: ``start``, then every step drawn from its Gaussian."""
        shape = torch.Size(sample_shape)
        with torch.no_grad():
            means = self.means.expand(*shape, *self.means.shape)
            x_next = means + self.stds * torch.randn_like(means)  # (*S, *B, K', H, A)
            first = means[..., 0, :, :]
            start = torch.zeros_like(first) if self.start is None else self.start.expand_as(first)
            return torch.cat([start.unsqueeze(-3), x_next], -3)

    @property
    def mode(self) -> torch.Tensor:
        return self.means

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The chain of the means (``start``, then each step's mean)."""
        start = torch.zeros_like(self.means[..., 0, :, :]) if self.start is None else self.start
        return torch.cat([start.unsqueeze(-3), self.means], -3)


class DiffusionChainActor(TensorDictModuleBase):
    """A :class:`~postbc.modules.diffusion.DiffusionPolicy`'s stochastic chain as a PPO actor (DPPO).

    ``actor.policy`` is a frozen deep copy of ``policy`` (registered, so ``actor.state_dict()`` is
    complete; the caller's policy is left untouched and trainable); ``actor.finetuned`` is a deep copy
    of ``policy.backbone`` (the only trainable parameters) and runs the last ``finetune_steps`` reverse
    steps. See the module docstring for the math.

    Args:
        policy: a :class:`~postbc.modules.diffusion.DiffusionPolicy` (``schedule``, ``backbone``,
            ``normalize_obs``, ``to_env_action``, ``horizon``, ``action_dim``).
        finetune_steps: ``K'``, the number of final reverse steps that are finetuned (1..K).
        sampler: "ddim" (with ``eta``, 1 by default = DPPO's DDIM variant) or "ddpm".
        num_steps: ``K``, reverse steps (default ``policy.num_inference_steps`` for DDIM, ``T`` for DDPM).
        eta: DDIM eta while sampling stochastically (ignored by "ddpm").
        min_std: floor of the std of the finetuned steps (sampling and log-prob).
        log_prob_clamp: clamp of the per-element log-densities.
        action_steps: ``h``, executed actions per chunk (default ``H``); "action" is their flat ``[h*A]``.
        per_step: the shape of "action_log_prob" and of ``get_dist(td).log_prob``: ``False`` (default) their
            mean over the finetuned steps ``[*B]``, one ratio per env sample for a stock ``ClipPPOLoss``;
            ``True``: ``[*B, K']``. :class:`~postbc.losses.dppo.DPPOLoss` reads "step_log_prob" either way.
        observation_key: the observation read (default "observation").
        action_key: where the flat executed chunk is written (default "action").
        chain_key: where the chain's states are written (default "chain").
        log_prob_key: where the chain's log-prob is written (default "action_log_prob").
        step_log_prob_key: where the per-step log-probs are written (default "step_log_prob").
        chunk_key: where the full chunk is written (default "action_chunk").

    Keys read: "observation" ``[*B, D]``.
    Keys written: "action" ``[*B, h*A]`` (env units, flat executed chunk for
    :class:`~postbc.transforms.ExecuteChunk`), "chain" ``[*B, K'+1, H, A]`` (normalized states of the
    finetuned steps), "action_log_prob" ``[*B]`` (or ``[*B, K']``), "step_log_prob" ``[*B, K']``,
    "action_chunk" ``[*B, H, A]`` (env units).

    Under ``set_exploration_type(DETERMINISTIC)`` the chain is deterministic (DDIM ``eta = 0``;
    DDPM: the means), DPPO's evaluation mode; :meth:`chunk_policy` wraps that for
    :func:`postbc.evaluate.evaluate` (and ``as_actor(actor.chunk_policy(), h)`` for a base env).
    ``log_prob_keys`` / ``dist_sample_keys`` make :class:`~torchrl.objectives.ClipPPOLoss` pick
    "action_log_prob" / "chain" by itself; with its default arguments (entropy bonus included) it trains
    the chain, and on a flat batch (``data.reshape(-1)``; TorchRL's statistics reduce the first dim
    only) every statistic it reports is a scalar.
    """

    def __init__(
        self,
        policy,
        *,
        finetune_steps: int,
        sampler: str = "ddim",
        num_steps: int | None = None,
        eta: float = 1.0,
        min_std: float = 0.1,
        log_prob_clamp: tuple[float, float] = (-5.0, 2.0),
        action_steps: int | None = None,
        per_step: bool = False,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        chain_key: NestedKey = CHAIN,
        log_prob_key: NestedKey = ACTION_LOG_PROB,
        step_log_prob_key: NestedKey = STEP_LOG_PROB,
        chunk_key: NestedKey = ACTION_CHUNK,
    ) -> None:
        super().__init__()
        for attr in ("schedule", "backbone", "normalize_obs", "to_env_action", "horizon", "action_dim"):
            if not hasattr(policy, attr):
                raise TypeError(f"DiffusionChainActor needs a DiffusionPolicy-like policy; it has no {attr!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        if num_steps is None:
            num_steps = policy.num_inference_steps if sampler == "ddim" else policy.schedule.num_train_steps
        timesteps = policy.schedule.timesteps(num_steps)  # (K,) descending
        if not 1 <= finetune_steps <= num_steps:
            raise ValueError(f"finetune_steps must be in [1, num_steps={num_steps}], got {finetune_steps}")
        horizon = int(policy.horizon)
        action_steps = horizon if action_steps is None else int(action_steps)
        if not 1 <= action_steps <= horizon:
            raise ValueError(f"action_steps must be in [1, horizon={horizon}], got {action_steps}")
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0 (the last reverse step has std 0 otherwise), got {min_std}")
        self.policy = copy.deepcopy(policy).requires_grad_(False)
        self.finetuned = copy.deepcopy(policy.backbone).requires_grad_(True)
        self.sampler, self.eta, self.min_std = sampler, float(eta), float(min_std)
        self.log_prob_clamp = (float(log_prob_clamp[0]), float(log_prob_clamp[1]))
        self.num_steps, self.finetune_steps, self.action_steps = int(num_steps), int(finetune_steps), action_steps
        self.per_step = per_step
        prev = torch.cat([timesteps[1:], timesteps.new_full((1,), -1)])  # (K,) t_prev, -1 = clean
        self.register_buffer("timesteps", timesteps, persistent=False)
        self.register_buffer("prev_timesteps", prev, persistent=False)
        # the same steps as Python ints: the sampling loop reads them without a device round trip
        self._steps, self._prev_steps = timesteps.tolist(), prev.tolist()
        self.observation_key, self.action_key, self.chain_key = observation_key, action_key, chain_key
        self.log_prob_key, self.step_log_prob_key, self.chunk_key = log_prob_key, step_log_prob_key, chunk_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key, chain_key, log_prob_key, step_log_prob_key, chunk_key]
        self.log_prob_keys = [log_prob_key]
        self.dist_sample_keys = [chain_key]

    # ------------------------------------------------------------------------------------ helpers
    def _eps(self, net, x: torch.Tensor, t, obs_n: torch.Tensor) -> torch.Tensor:
        """``net(x [*S, H*A], t () or [*S], obs [*S, D]) -> eps [*S, H, A]`` (the DiffusionPolicy backbone contract).

        An unbatched chunk ``[H, A]`` (what a collector passes) gets a batch dim of 1 for the call.
        """
        if x.ndim == 2:
            return self._eps(net, x.unsqueeze(0), t, obs_n.unsqueeze(0)).squeeze(0)  # (H, A)
        batch = x.shape[:-2]
        t = torch.as_tensor(t, device=x.device, dtype=x.dtype)  # () shared by the batch, or (*S,)
        eps = net(x.flatten(-2), t, obs_n.expand(*batch, obs_n.shape[-1]))
        return eps.unflatten(-1, x.shape[-2:])  # (*S, H, A)

    def _step(self, x, t, t_prev, eps, *, deterministic: bool):
        """``(mean, std)`` of one reverse step; the finetuned-step std floor is applied by the caller."""
        sched = self.policy.schedule
        if self.sampler == "ddim":
            _, mean, std = sched.ddim_step(
                x, t, t_prev, eps, eta=0.0 if deterministic else self.eta, noise=torch.zeros_like(x)
            )
        else:
            _, mean, std = sched.ddpm_step(x, t, t_prev, eps, noise=torch.zeros_like(x))
        return mean, std

    def _check_obs(self, observation: torch.Tensor) -> None:
        if observation.shape[-1] != self.policy.obs_dim:
            raise ValueError(
                f"DiffusionChainActor: {self.observation_key!r} has last dim {observation.shape[-1]}, "
                f"expected obs_dim={self.policy.obs_dim}"
            )

    # ------------------------------------------------------------------------------------ API
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sample the chain (stochastic unless the exploration type is deterministic) and write the keys."""
        if self.observation_key not in tensordict.keys(include_nested=True):
            raise KeyError(f"DiffusionChainActor: the input has no {self.observation_key!r} entry")
        observation = tensordict.get(self.observation_key)
        self._check_obs(observation)
        deterministic = acting_deterministically()
        obs_n = self.policy.normalize_obs(observation)
        batch = observation.shape[:-1]
        x = torch.randn(*batch, self.policy.horizon, self.policy.action_dim, device=observation.device)
        first_ft = self.num_steps - self.finetune_steps
        chain, means, stds = [], [], []
        steps, prev_steps = self._steps, self._prev_steps
        for i in range(self.num_steps):
            t, t_prev = steps[i], prev_steps[i]
            finetuned = i >= first_ft
            if i == first_ft:
                chain.append(x)
            net = self.finetuned if finetuned else self.policy.backbone
            mean, std = self._step(x, t, t_prev, self._eps(net, x, t, obs_n), deterministic=deterministic)
            if finetuned:
                std = std.clamp_min(self.min_std)
                means.append(mean)
                stds.append(std)
            x = mean if deterministic else mean + std * torch.randn_like(mean)
            if finetuned:
                chain.append(x)
        chain_t = torch.stack(chain, -3)  # (*B, K'+1, H, A)
        dist = ChainDistribution(
            torch.stack(means, -3),  # (*B, K', H, A)
            torch.stack(stds, -3),  # (*B, K', H, A)
            action_steps=self.action_steps,
            log_prob_clamp=self.log_prob_clamp,
            per_step=self.per_step,
        )
        chunk = self.policy.to_env_action(x)  # (*B, H, A)
        step_log_prob = dist.log_prob_per_step(chain_t)  # (*B, K')
        tensordict.set(self.chain_key, chain_t)
        tensordict.set(self.log_prob_key, dist._reduce(step_log_prob))
        tensordict.set(self.step_log_prob_key, step_log_prob)
        tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.action_key, flatten_chunk(chunk[..., : self.action_steps, :]))  # (*B, h*A)
        return tensordict

    def get_dist(self, tensordict: TensorDictBase) -> ChainDistribution:
        """The finetuned steps' Gaussians given the stored chain; one (differentiable) network call.

        All ``K'`` steps are evaluated in one batched pass of ``finetuned`` on ``[*B, K']`` inputs
        (eager, as ClipPPOLoss needs: the parameters are used inside this call).
        """
        observation = tensordict.get(self.observation_key)
        chain = tensordict.get(self.chain_key)
        kp = self.finetune_steps
        if chain.shape[-3] != kp + 1:
            raise ValueError(
                f"DiffusionChainActor: {self.chain_key!r} has shape {tuple(chain.shape)}, expected "
                f"[*B, {kp + 1}, H, A] (finetune_steps + 1 states)"
            )
        x = chain[..., :-1, :, :]  # (*B, K', H, A)
        t = self.timesteps[-kp:]  # (K',)
        t_prev = self.prev_timesteps[-kp:]  # (K',)
        batch = x.shape[:-2]  # (*B, K')
        obs_n = self.policy.normalize_obs(observation).unsqueeze(-2)  # (*B, 1, D)
        eps = self._eps(self.finetuned, x, t.expand(batch), obs_n)  # (*B, K', H, A)
        mean, std = self._step(x, t.expand(batch), t_prev.expand(batch), eps, deterministic=False)
        return ChainDistribution(
            mean,
            std.clamp_min(self.min_std),
            action_steps=self.action_steps,
            log_prob_clamp=self.log_prob_clamp,
            per_step=self.per_step,
            start=chain[..., 0, :, :],
        )

    def chunk_policy(self, *, deterministic: bool = True) -> ChunkPolicy:
        """A module writing the env-unit chunk ``[*B, H, A]`` as "action" (for :func:`postbc.evaluate.evaluate`)."""
        return ChunkPolicy(self, deterministic=deterministic, action_key=self.action_key, chunk_key=self.chunk_key)

    def extra_repr(self) -> str:
        return (
            f"sampler={self.sampler!r}, num_steps={self.num_steps}, finetune_steps={self.finetune_steps}, "
            f"eta={self.eta}, min_std={self.min_std}, action_steps={self.action_steps}, per_step={self.per_step}"
        )


class ChunkPolicy(TensorDictModuleBase):
    """Run a chunk actor and expose its full env-unit chunk ``chunk_key`` ``[*B, H, A]`` as "action".

    :func:`postbc.evaluate.evaluate` executes ``action_steps`` of a ``[H, A]`` chunk itself, so the
    finetuning actors (which write a flat executed chunk) are evaluated through this view.
    ``deterministic=True`` runs the actor under ``set_exploration_type(DETERMINISTIC)``.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import DiffusionPolicy
    >>> actor = DiffusionChainActor(DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1), finetune_steps=2)
    >>> actor.chunk_policy()(TensorDict(observation=torch.randn(3), batch_size=[]))["action"].shape
    torch.Size([4, 2])
    """

    def __init__(
        self,
        actor,
        *,
        deterministic: bool = True,
        action_key: NestedKey = keys.ACTION,
        chunk_key: NestedKey = ACTION_CHUNK,
    ) -> None:
        super().__init__()
        self.actor, self.deterministic = actor, deterministic
        self.action_key, self.chunk_key = action_key, chunk_key
        self.in_keys = list(actor.in_keys)
        self.out_keys = [action_key, chunk_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mode = ExplorationType.DETERMINISTIC if self.deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            out = self.actor(tensordict)
        return out.set(self.action_key, out.get(self.chunk_key))
