"""The base class every GBC policy family shares: keys, the normalizer, clipping and ``sample``.

A subclass implements one method, :meth:`GBCPolicy.act_normalized`, which maps normalized
observations (and, for noise families, a normalized initial noise) to a normalized action chunk.
The base class turns that into a TensorDict module in env units:

.. math::

    a = \\operatorname{denorm}\\big(\\operatorname{clip}_{[-1, 1]}(f(\\operatorname{norm}(s), w))\\big)

The normalizer maps the env action box to ``[-1, 1]``, so clipping in normalized space keeps every
action inside the box.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> class Zero(GBCPolicy):
    ...     def act_normalized(self, obs_normalized, noise=None):
    ...         return obs_normalized.new_zeros(*obs_normalized.shape[:-1], self.horizon, self.action_dim)
    >>> policy = Zero(obs_dim=3, action_dim=2, horizon=4)
    >>> policy(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["action"].shape
    torch.Size([5, 4, 2])
    >>> policy.sample(TensorDict(observation=torch.randn(5, 3), batch_size=[5]), num_samples=7).shape
    torch.Size([7, 5, 4, 2])
"""

from __future__ import annotations

import sys

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.nn.probabilistic import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from postbc import keys
from postbc.data.normalizer import Normalizer

# the exploration types under which a policy acts deterministically (``set_exploration_type(DETERMINISTIC)``)
DETERMINISTIC_INTERACTIONS = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN)


def self_guided(predict, x: torch.Tensor, obs: torch.Tensor, stale_obs: torch.Tensor, guidance: float) -> torch.Tensor:
    """Self-guidance (So et al. 2025): ``(1 + w) f(x, o_t) - w f(x, o_stale)``, both in one call of ``predict``.

    ``predict(x, obs)`` is the denoiser at the current step (epsilon or velocity), called once on a leading
    pair dimension: ``x`` ``[2, *B, H, A]`` and observations ``[2, *B, D]`` (current, stale).
    """
    batch = x.shape[:-2]
    pair_obs = torch.stack([obs.expand(*batch, obs.shape[-1]), stale_obs.expand(*batch, stale_obs.shape[-1])])
    pair = predict(x.expand(2, *x.shape), pair_obs)  # (2, *B, H, A)
    return (1 + guidance) * pair[0] - guidance * pair[1]


def calling_env(module, depth: int = 8) -> EnvBase | None:
    """The TorchRL env whose ``rollout`` (or whose collector) calls ``module`` itself, else ``None``.

    Walks up the frames above ``module.forward``: the module's own frames (``nn.Module.__call__``, a
    subclass's ``forward``) are passed over; the first other frame decides. A frame of an
    :class:`~torchrl.envs.EnvBase` (``env.rollout``) gives that env, a frame of a TorchRL collector its
    ``env``; any other caller (a wrapper such as ``as_actor``'s actor, a loss, user code) gives ``None``.
    """
    if torch.compiler.is_compiling():
        return None
    frame = sys._getframe(1)
    for _ in range(depth):
        frame = frame.f_back
        if frame is None:
            return None
        owner = frame.f_locals.get("self", None)
        if owner is module:
            continue
        if isinstance(owner, EnvBase):
            return owner
        if type(owner).__module__.startswith("torchrl.collectors"):
            env = getattr(owner, "env", None)
            return env if isinstance(env, EnvBase) else None
        return None
    return None


def acting_deterministically() -> bool:
    """True under TorchRL's deterministic exploration types: noise families then decode ``w = 0``, the
    discrete families (BeT, tokens) take the argmax bin and do not dither."""
    return interaction_type() in DETERMINISTIC_INTERACTIONS


class GBCPolicy(TensorDictModuleBase):
    """Shared base of the GBC policies: observation (+ optional noise) -> action chunk in env units.

    Args:
        obs_dim: observation size D (last dim of "observation").
        action_dim: action size A.
        horizon: chunk length H; the policy writes ``[*B, H, A]``.
        normalizer: a fitted :class:`~postbc.data.normalizer.Normalizer`; ``None`` means identity.
        observation_key: the observation read (default "observation", as in :mod:`postbc.keys`).
        action_key: where the chunk is written (default "action").
        noise_key: the optional initial noise read (default "noise").

    Keys read: ``observation_key`` ``[*B, D]``; if :attr:`supports_noise` and present, ``noise_key``
    ``[*B, H, A]`` (normalized-space initial noise). Keys written: ``action_key`` ``[*B, H, A]``.

    Subclasses implement :meth:`act_normalized`. The class attribute :attr:`supports_noise` says
    whether the action is a deterministic function of an explicit noise (DSRL's steering hook).
    """

    supports_noise: bool = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        noise_key: NestedKey = keys.NOISE,
    ) -> None:
        super().__init__()
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim), ("horizon", horizon)):
            if int(value) < 1:
                raise ValueError(f"{type(self).__name__}: {name} must be >= 1, got {value}")
        self.obs_dim, self.action_dim, self.horizon = int(obs_dim), int(action_dim), int(horizon)
        if normalizer is None:
            normalizer = Normalizer.identity(self.obs_dim, self.action_dim)
        if normalizer.obs_dim != self.obs_dim or normalizer.action_dim != self.action_dim:
            raise ValueError(
                f"{type(self).__name__}: normalizer has obs_dim={normalizer.obs_dim}, "
                f"action_dim={normalizer.action_dim}; the policy has obs_dim={self.obs_dim}, "
                f"action_dim={self.action_dim}"
            )
        self.normalizer = normalizer
        self.observation_key, self.action_key, self.noise_key = observation_key, action_key, noise_key
        # "noise" is optional, so it is not an in_key (collectors and TensorDictSequential would require it).
        self.in_keys = [observation_key]
        self.out_keys = [action_key]

    @property
    def chunk_shape(self) -> tuple[int, int]:
        """``(H, A)``: the shape of one action chunk, and of one "noise" sample for noise families."""
        return (self.horizon, self.action_dim)

    # ----------------------------------------------------------------------------- subclass hook
    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized observations ``[*B, D]`` (+ noise ``[*B, H, A]``) -> normalized chunk ``[*B, H, A]``.

        The result need not be clipped; :meth:`to_env_action` clips it. Families without
        :attr:`supports_noise` ignore ``noise``.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement act_normalized")

    # ----------------------------------------------------------------------------- unit helpers
    def normalize_obs(self, observation: torch.Tensor) -> torch.Tensor:
        """Env-unit observation -> normalized observation (same shape)."""
        return self.normalizer.normalize_obs(observation)

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """Env-unit action (or chunk ``[*B, H, A]``) -> normalized units (same shape)."""
        return self.normalizer.normalize_action(action)

    def to_env_action(self, action_normalized: torch.Tensor) -> torch.Tensor:
        """Clip a normalized chunk to ``[-1, 1]``, denormalize, and clip to the env box (float safety)."""
        action = self.normalizer.denormalize_action(action_normalized.clamp(-1.0, 1.0))
        return self.normalizer.clip_action(action)

    def _check_obs(self, observation: torch.Tensor) -> None:
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"{type(self).__name__}: {self.observation_key!r} has last dim {observation.shape[-1]}, "
                f"expected obs_dim={self.obs_dim} (shape {tuple(observation.shape)})"
            )

    def _check_env_action(self) -> None:
        """An env's rollout or a collector calling the policy itself must take chunks ``[H, A]`` as actions.

        A TorchRL env steps the action its spec names; a base env's is one action ``[A]``, and a chunk
        there fails inside the simulator (Meta-World: "operands could not be broadcast together"). This
        names the adapter instead. Policies called through a wrapper (``as_actor``, ``ChunkActor``, ...)
        are not checked.
        """
        env = calling_env(self)
        if env is None or self.action_key not in env.full_action_spec.keys(True):
            return
        event = tuple(env.full_action_spec[self.action_key].shape[env.batch_dims :])
        if event == self.chunk_shape:
            return
        name, chunk = type(self).__name__, self.chunk_shape
        if len(event) == 1 and event[0] != self.action_dim and event[0] % self.action_dim == 0:
            fix = (f"that env executes a flat chunk of {event[0] // self.action_dim} actions per step (ExecuteChunk): "
                   f"give it postbc.evaluate.ChunkActor(policy, {event[0] // self.action_dim})")  # fmt: skip
        else:
            fix = ("give the env an actor that serves the chunk one action per step: "
                   "env.rollout(n, postbc.modules.as_actor(policy, action_steps)) or "
                   "Collector(env, postbc.modules.as_actor(policy, action_steps), ...)")  # fmt: skip
        raise ValueError(
            f"{name} writes an action chunk of shape {chunk} ([H, A]) per call, but {type(env).__name__} "
            f"steps {self.action_key!r} of shape {event} (its action spec): {fix}"
        )

    def _check_noise(self, noise: torch.Tensor, observation: torch.Tensor) -> None:
        expected = (*observation.shape[:-1], *self.chunk_shape)
        if tuple(noise.shape) != expected:
            raise ValueError(
                f"{type(self).__name__}: {self.noise_key!r} has shape {tuple(noise.shape)}, expected {expected} "
                "([*B, H, A], normalized units)"
            )

    # ----------------------------------------------------------------------------- public API
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``action_key`` ``[*B, H, A]`` (env units, inside the box) into ``tensordict``.

        Called by ``env.rollout`` or a collector directly on an env whose action spec is not ``[H, A]``
        (a base env steps one action ``[A]``), it raises a ``ValueError`` naming the adapter,
        :func:`postbc.modules.as_actor`, instead of letting the chunk reach the simulator.
        """
        self._check_env_action()
        if self.observation_key not in tensordict.keys(include_nested=True):
            raise KeyError(f"{type(self).__name__}: the input has no {self.observation_key!r} entry")
        observation = tensordict.get(self.observation_key)
        self._check_obs(observation)
        noise = tensordict.get(self.noise_key, None) if self.supports_noise else None
        if noise is not None:
            self._check_noise(noise, observation)
        elif self.supports_noise and acting_deterministically():
            # TorchRL's deterministic exploration: the chunk of the initial noise's mode, w = 0
            noise = observation.new_zeros((*observation.shape[:-1], *self.chunk_shape))  # (*B, H, A)
        action = self.act_normalized(self.normalize_obs(observation), noise)
        tensordict.set(self.action_key, self.to_env_action(action))
        return tensordict

    def get_dist(self, tensordict: TensorDictBase):
        """GBC policies have no tractable action log-prob: a PPO loss reaching for one gets this message.

        TorchRL's ``ClipPPOLoss`` asks its actor for ``get_dist``; for DPPO wrap a diffusion policy in
        :class:`postbc.modules.DiffusionChainActor`, whose denoising chain has per-step Gaussian log-probs.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no action log-prob for a policy-gradient loss; wrap a DiffusionPolicy in "
            "postbc.modules.DiffusionChainActor (DPPO: per-step log-probs of the denoising chain), or finetune "
            "with DSRL / Best-of-N, which need none"
        )

    def sample(self, tensordict: TensorDictBase, num_samples: int) -> torch.Tensor:
        """``num_samples`` chunks per observation in one batched call: ``[N, *B, H, A]`` in env units.

        The observation is expanded to ``[N, *B, D]`` and every network pass runs on the whole
        ``N * prod(B)`` batch (fresh noise per sample for noise families). ``tensordict`` is not modified.
        """
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        observation = tensordict.get(self.observation_key)
        self._check_obs(observation)
        obs = self.normalize_obs(observation).expand(num_samples, *observation.shape)  # (N, *B, D)
        return self.to_env_action(self.act_normalized(obs, None))  # (N, *B, H, A)

    def decode(self, observation: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Deterministic map (env-unit observation ``[*B, D]``, normalized noise ``[*B, H, A]``) -> env action.

        Only for families with :attr:`supports_noise`; it is what ``forward`` computes when "noise" is given.
        """
        if not self.supports_noise:
            raise TypeError(f"{type(self).__name__} does not take noise (supports_noise is False)")
        self._check_obs(observation)
        self._check_noise(noise, observation)
        return self.to_env_action(self.act_normalized(self.normalize_obs(observation), noise))

    def extra_repr(self) -> str:
        return f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, horizon={self.horizon}"
