"""DSRL's noise-action env: the env action is the initial noise of a frozen diffusion/flow policy.

DSRL (Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space RL") never changes
the pretrained policy ``pi_dp``. It trains a policy over its *initial noise* instead: the agent
picks ``w`` in the box ``[-b, b]^{H A}`` (``b = noise_bound``, 1.5 in the paper), and the frozen
policy decodes it with its deterministic sampler (DDIM with eta = 0, or the flow's Euler ODE):

.. math::

    a_{0:H} = \\pi_{dp}(s, w), \\qquad a_{\\text{exec}} = a_{0:h},

of which the first ``h`` actions (``ExecuteChunk.action_steps``) run in the base env. The noise-action
MDP has the same states and rewards as the chunk MDP, so any off-the-shelf continuous-control RL
algorithm (TorchRL's ``SACLoss``, here) trains on it unchanged.

:class:`NoiseToAction` is appended *after* :class:`~postbc.transforms.ExecuteChunk`::

    env = TransformedEnv(base, ExecuteChunk(h, gamma))
    env.append_transform(NoiseToAction(policy))

Its action spec is a flat ``Bounded(-b, b, [H * A])`` (flat, so stock TanhNormal actors, MLPs and
``ValueOperator`` critics work), and it writes the executed chunk ``a_{0:h}`` flattened ``[h * A]``
(env units) under ``("next", "executed_chunk")`` of every transition, so DSRL-NA's action-space
critic can train on it from the replay buffer.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.transforms import Compose, Transform

from postbc import keys
from postbc.devices import module_device
from postbc.transforms.execute_chunk import ExecuteChunk


def _may_chunk(env) -> bool:
    """Whether ``env`` executes chunks: an :class:`ExecuteChunk` among its transforms (through ``Compose`` and
    wrapped envs), or a batched env, whose sub-envs' transforms cannot be seen from here."""
    stack = []
    while isinstance(env, TransformedEnv):
        stack.append(env.transform)
        env = env.base_env
    while stack:
        t = stack.pop()
        if isinstance(t, ExecuteChunk):
            return True
        if isinstance(t, Compose):
            stack.extend(t.transforms)
    return isinstance(env, BatchedEnvBase)


def check_noise_policy(policy) -> None:
    """Raise a TypeError unless ``policy`` takes an explicit initial noise (``supports_noise`` and ``decode``)."""
    if not getattr(policy, "supports_noise", False) or not callable(getattr(policy, "decode", None)):
        raise TypeError(
            f"DSRL needs a policy whose action is a deterministic function of an explicit noise "
            f"(supports_noise=True and a decode(observation, noise) method, e.g. DiffusionPolicy or FlowPolicy); "
            f"got {type(policy).__name__} (supports_noise={getattr(policy, 'supports_noise', None)})"
        )


def decode_executed(policy, observation: torch.Tensor, noise: torch.Tensor, action_steps: int) -> torch.Tensor:
    """The executed part of the decoded chunk, flattened: ``pi_dp(s, w)[:h]`` ``[*B, h * A]`` (env units).

    Args:
        policy: a frozen noise policy (``decode(observation [*B, D], noise [*B, H, A]) -> [*B, H, A]``).
        observation: ``[*B, D]``.
        noise: flat noise ``[*B, H * A]`` (time-major, like :func:`postbc.data.chunks.flatten_chunk`).
        action_steps: ``h <= H``.

    Runs under ``torch.no_grad()`` (the policy is frozen), on the policy's device: ``observation`` and ``noise``
    are moved there and the chunk comes back on ``observation``'s device (an env on the CPU can decode with a
    policy on a GPU).

    >>> from postbc.modules.diffusion import DiffusionPolicy
    >>> policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1)
    >>> decode_executed(policy, torch.zeros(5, 3), torch.zeros(5, 8), 2).shape
    torch.Size([5, 4])
    """
    horizon, action_dim = policy.horizon, policy.action_dim
    if noise.shape[-1] != horizon * action_dim:
        raise ValueError(
            f"noise has last dim {noise.shape[-1]}, expected H * A = {horizon} * {action_dim} "
            f"(shape {tuple(noise.shape)})"
        )
    home, device = observation.device, module_device(policy, observation.device)
    with torch.no_grad():
        chunk = policy.decode(observation.to(device), noise.to(device).unflatten(-1, (horizon, action_dim)))
    return chunk[..., :action_steps, :].flatten(-2).to(home)  # (*B, h*A)


class NoiseToAction(Transform):
    """Env transform: flat noise action ``w`` ``[H * A]`` -> the frozen policy's executed chunk ``[h * A]``.

    .. math::

        w \\in [-b, b]^{H A} \\;\\mapsto\\;
        \\operatorname{flatten}\\big(\\pi_{dp}(s, \\operatorname{clip}(w, -b, b))_{0:h}\\big)

    Args:
        policy: a pretrained policy with ``supports_noise`` (``DiffusionPolicy``, ``FlowPolicy``); it is
            frozen here (``requires_grad_(False)``, kept in eval mode) and decoded under ``no_grad``.
        noise_bound: ``b``; the action spec becomes ``Bounded(-b, b, [H * A])`` and the noise is clipped to it.
        unit_box: the action is ``u = w / b`` on ``Bounded(-1, 1, [H * A])`` (the noise is ``b u``): DSRL's
            actor lives on the unit box, where a TanhNormal's log-probability carries no ``H A log b`` per
            decision into SAC's soft value (``make_dsrl_sac``); DSRL-NA's loss needs the ``[-b, b]`` action.
        action_steps: ``h``; default: the parent's (``ExecuteChunk``'s) flat action size divided by ``A``.
        executed_key: where the executed chunk ``[h * A]`` is written (an observation-spec entry, so it
            is in ``("next", executed_key)`` of every transition; reset writes zeros).
        action_key: the env's action key (noise on input, the executed chunk for the parent).
        observation_key: the observation the policy is conditioned on (default: the policy's).

    Keys read: ``action_key`` (noise ``[*B, H * A]``), ``observation_key``. Keys written:
    ``("next", executed_key)``; the parent receives ``action_key`` ``[*B, h * A]``.

    Example:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from postbc.envs.bandit import ContextualBandit
        >>> from postbc.modules.diffusion import DiffusionPolicy
        >>> from postbc.transforms.execute_chunk import ExecuteChunk
        >>> policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
        >>> env = TransformedEnv(ContextualBandit(max_steps=4), ExecuteChunk(2))
        >>> env.append_transform(NoiseToAction(policy, noise_bound=1.5))
        TransformedEnv(...)
        >>> env.action_spec.shape, env.action_spec.space.high[0].item()
        (torch.Size([6]), 1.5)
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "executed_chunk"].shape[-1]
        4
    """

    def __init__(
        self,
        policy,
        *,
        noise_bound: float = 1.5,
        unit_box: bool = False,
        action_steps: int | None = None,
        executed_key: NestedKey = keys.EXECUTED_CHUNK,
        action_key: NestedKey = keys.ACTION,
        observation_key: NestedKey | None = None,
    ) -> None:
        check_noise_policy(policy)
        if not noise_bound > 0:
            raise ValueError(f"noise_bound must be > 0, got {noise_bound}")
        if action_steps is not None and not 1 <= int(action_steps) <= policy.horizon:
            raise ValueError(f"action_steps must be in [1, H={policy.horizon}], got {action_steps}")
        super().__init__(in_keys=[], out_keys=[executed_key], in_keys_inv=[action_key], out_keys_inv=[action_key])
        # its own frozen copy: the caller's policy keeps its gradients and train/eval mode
        self.policy = copy.deepcopy(policy).requires_grad_(False).eval()
        self.noise_bound = float(noise_bound)
        self.unit_box = bool(unit_box)
        self._action_steps = None if action_steps is None else int(action_steps)
        self.executed_key, self.action_key = executed_key, action_key
        self.observation_key = observation_key if observation_key is not None else policy.observation_key
        self._last_chunk: torch.Tensor | None = None

    def train(self, mode: bool = True):
        """The frozen policy stays in eval mode whatever ``mode`` is."""
        super().train(mode)
        self.policy.eval()
        return self

    @property
    def action_bound(self) -> float:
        """The bound of the env's action box: 1 with ``unit_box`` (the action is ``w / b``), else ``b``."""
        return 1.0 if self.unit_box else self.noise_bound

    def to_noise(self, action: torch.Tensor) -> torch.Tensor:
        """The policy's noise ``w`` (``[-b, b]``) of an env action: ``b * u`` on the unit box, else the action."""
        return action * self.noise_bound if self.unit_box else action

    def to_action(self, noise: torch.Tensor) -> torch.Tensor:
        """The env action of a noise ``w``: ``w / b`` on the unit box, else ``w`` (the inverse of :meth:`to_noise`)."""
        return noise / self.noise_bound if self.unit_box else noise

    @property
    def noise_dim(self) -> int:
        """``H * A``: the size of the flat noise action."""
        return self.policy.horizon * self.policy.action_dim

    @property
    def action_steps(self) -> int:
        """``h``: given to the constructor, or read from the parent's flat action ``[h * A]``."""
        if self._action_steps is None:
            parent = self.parent
            if parent is None:
                raise RuntimeError(
                    "NoiseToAction: action_steps is unknown; pass action_steps= or append the transform to an env "
                    "that ends with ExecuteChunk"
                )
            flat = parent.full_action_spec[self.action_key].shape[-1]
            if flat == self.policy.action_dim and not _may_chunk(parent):
                raise RuntimeError(
                    "NoiseToAction: its env has no ExecuteChunk, so each step would execute one action of the "
                    "decoded chunk; append ExecuteChunk(h) before NoiseToAction, or pass action_steps=1 to mean it"
                )
            a = self.policy.action_dim
            if flat % a != 0 or not 1 <= flat // a <= self.policy.horizon:
                raise ValueError(
                    f"NoiseToAction: the parent's action {self.action_key!r} has size {flat}, which is not h * A "
                    f"with A={a} and 1 <= h <= H={self.policy.horizon}; append ExecuteChunk(h) before NoiseToAction"
                )
            self._action_steps = flat // a
        return self._action_steps

    def decode(self, observation: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Executed chunk ``[*B, h * A]`` (env units) for ``observation`` ``[*B, D]`` and flat noise ``[*B, H * A]``.

        ``noise`` is the env's action (``w``, or ``u = w / b`` with ``unit_box``); ``w`` is clipped to
        ``[-b, b]`` first, exactly as in an env step.
        """
        noise = self.to_noise(noise).clamp(-self.noise_bound, self.noise_bound)
        return decode_executed(self.policy, observation, noise, self.action_steps)

    # ---- specs -------------------------------------------------------------------------------
    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        leaf = action_spec[self.action_key]
        expected = self.action_steps * self.policy.action_dim
        if leaf.shape[-1] != expected:
            raise ValueError(
                f"NoiseToAction: the parent's action has shape {tuple(leaf.shape)}, expected [..., {expected}]"
            )
        b = self.action_bound
        shape = torch.Size([*leaf.shape[:-1], self.noise_dim])  # (*B, H*A)
        action_spec[self.action_key] = Bounded(-b, b, shape=shape, dtype=leaf.dtype, device=leaf.device)
        input_spec["full_action_spec"] = action_spec
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = torch.Size([*observation_spec.shape, self.action_steps * self.policy.action_dim])  # (*B, h*A)
        observation_spec[self.executed_key] = Unbounded(
            shape=shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    # ---- stepping ----------------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.observation_key not in tensordict.keys(include_nested=True):
            raise KeyError(f"NoiseToAction: the input has no {self.observation_key!r} entry to condition on")
        noise = tensordict.get(self.action_key)
        if noise.shape[-1] != self.noise_dim:
            raise ValueError(
                f"NoiseToAction: action {self.action_key!r} has shape {tuple(noise.shape)}, expected noise "
                f"[..., H * A = {self.noise_dim}]"
            )
        chunk = self.decode(tensordict.get(self.observation_key), noise)  # (*B, h*A)
        self._last_chunk = chunk  # _step writes it to "next" (ExecuteChunk runs _step on a chunk cut short too)
        return tensordict.set(self.action_key, chunk)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        chunk, self._last_chunk = self._last_chunk, None
        return next_tensordict.set(self.executed_key, chunk)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._last_chunk = None
        shape = (*tensordict_reset.batch_size, self.action_steps * self.policy.action_dim)  # (*B, h*A)
        return tensordict_reset.set(self.executed_key, torch.zeros(shape, device=tensordict_reset.device))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "NoiseToAction is an env transform; to decode a batch of noise use NoiseToAction.decode(observation, noise)"
        )
