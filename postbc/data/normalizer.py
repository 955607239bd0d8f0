"""One affine map to [-1, 1] per dimension, shared by the ensemble, the noise transforms and the policy.

The action range comes from the env's action spec (so a posterior-noised target beyond the demos'
own range is still inside the box the policy can reach); the observation range comes from the
clean demos. Dimensions whose range is below ``eps`` (Meta-World has many constant observation
slots) are only centred, with scale 1, so they never blow up.

Math: ``norm(x) = (x - center) / half_range`` and ``denorm(y) = y * half_range + center``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> demos = TensorDict(observation=torch.tensor([[0., 5.], [2., 5.]]),
    ...                    action=torch.tensor([[0.], [10.]]), batch_size=[2])
    >>> norm = Normalizer.fit(demos, action_low=torch.zeros(1), action_high=torch.full((1,), 10.))
    >>> norm.normalize_action(torch.tensor([[5.], [10.]]))
    tensor([[0.],
            [1.]])
    >>> norm.normalize_obs(torch.tensor([[1., 5.]]))   # the constant dim is only centred
    tensor([[0., 0.]])
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from postbc import keys


def _warn_outside_box(act: torch.Tensor, low, high, key: NestedKey, eps: float) -> None:
    """Warn when the actions ``act`` ``(N, A)`` lie beyond the box ``[low, high]`` by over 0.1% of its half-range."""
    low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
    high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
    if low.shape[0] != act.shape[-1]:
        return  # the constructor names the mismatch
    half = ((high - low) / 2).clamp_min(eps)
    reach = ((act - (high + low) / 2).abs() / half).max(0).values  # per dim, in half-ranges
    if bool((reach > 1.001).any()):
        dim = int(reach.argmax())
        warnings.warn(
            f"Normalizer.fit: {key!r} reaches max |a| = {float(act.abs().max()):.4g}, outside the action box "
            f"(dim {dim}: [{float(low[dim]):.4g}, {float(high[dim]):.4g}], reached {float(reach[dim]):.3g}x its "
            "half-range); the normalized targets lie beyond [-1, 1]: are the demos in the env's action units?",
            stacklevel=3,
        )


def _bounds_from_spec(action_spec) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(low, high) of a Bounded action spec (or a Composite holding "action"), or None if unbounded."""
    spec = action_spec
    if hasattr(spec, "keys") and keys.ACTION in spec.keys():
        spec = spec[keys.ACTION]
    space = getattr(spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        return None
    low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        return None
    return low, high


class Normalizer(nn.Module):
    """Per-dimension affine map of observations and actions to [-1, 1], stored as buffers.

    Args:
        obs_low: lower end of the observation range ``[D_obs]``.
        obs_high: upper end of the observation range ``[D_obs]``.
        action_low: lower end of the action range ``[A]`` (the env's action box).
        action_high: upper end of the action range ``[A]``.
        eps: half-ranges below this are treated as constant (scale 1, centred only).

    Works on any leading shape: ``[*B, D]``, ``[*B, To, D]`` and chunks ``[*B, H, A]`` all broadcast
    over the last dimension. Its state dict travels with every module that owns it.
    """

    def __init__(
        self,
        obs_low: torch.Tensor,
        obs_high: torch.Tensor,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        *,
        eps: float = 1e-4,
    ) -> None:
        super().__init__()
        self.eps = float(eps)
        for name, low, high in (("obs", obs_low, obs_high), ("action", action_low, action_high)):
            low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
            high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
            if low.shape != high.shape:
                raise ValueError(f"{name}_low {tuple(low.shape)} and {name}_high {tuple(high.shape)} differ")
            if (high < low).any():
                raise ValueError(
                    f"{name}_high < {name}_low in dims {torch.nonzero(high < low).flatten().tolist()}"
                )
            half = (high - low) / 2
            scale = torch.where(half < self.eps, torch.ones_like(half), half)
            self.register_buffer(f"{name}_center", (high + low) / 2)
            self.register_buffer(f"{name}_scale", scale)
            self.register_buffer(f"{name}_low", low)
            self.register_buffer(f"{name}_high", high)

    @classmethod
    def identity(cls, obs_dim: int, action_dim: int) -> Normalizer:
        """The map that changes nothing (what ``normalizer=None`` means everywhere).

        >>> Normalizer.identity(3, 2).normalize_action(torch.ones(2))
        tensor([1., 1.])
        """
        return cls(-torch.ones(obs_dim), torch.ones(obs_dim), -torch.ones(action_dim), torch.ones(action_dim))

    @classmethod
    def fit(
        cls,
        demos: TensorDictBase,
        *,
        action_spec=None,
        action_low: torch.Tensor | None = None,
        action_high: torch.Tensor | None = None,
        obs_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        eps: float = 1e-4,
    ) -> Normalizer:
        """Fit on clean demos: observation range from the data, action range from the env.

        The action range is taken, in order, from ``action_low``/``action_high``, from a bounded
        ``action_spec``, or else from the demo actions themselves. Demo actions beyond the box (by more
        than 0.1% of its half-range: demos in other units than the env's?) are kept as they are, with a
        warning naming the key and their largest ``|a|``.
        """
        for key in (obs_key, action_key):
            if key not in demos.keys(include_nested=True):
                raise KeyError(f"Normalizer.fit: demos have no key {key!r}; keys are {list(demos.keys())}")
        from postbc.data.demos import check_finite

        check_finite(demos.select(obs_key, action_key), "Normalizer.fit")
        if demos.batch_size.numel() == 0:
            raise ValueError("Normalizer.fit: the demos have no rows")
        obs = demos.get(obs_key).float()
        obs = obs.reshape(-1, obs.shape[-1])  # (N, D_obs)
        act = demos.get(action_key).float()
        act = act.reshape(-1, act.shape[-1])  # (N, A)
        if (action_low is None) != (action_high is None):
            raise ValueError("give both action_low and action_high, or neither")
        if action_low is None and action_spec is not None:
            bounds = _bounds_from_spec(action_spec)
            if bounds is not None:
                action_low, action_high = bounds
        if action_low is None:
            action_low, action_high = act.min(0).values, act.max(0).values
        else:
            _warn_outside_box(act, action_low, action_high, action_key, eps)
        return cls(obs.min(0).values, obs.max(0).values, action_low, action_high, eps=eps)

    @property
    def obs_dim(self) -> int:
        return self.obs_center.shape[-1]

    @property
    def action_dim(self) -> int:
        return self.action_center.shape[-1]

    def _check(self, x: torch.Tensor, dim: int, what: str) -> None:
        if x.shape[-1] != dim:
            raise ValueError(
                f"Normalizer: {what} has last dim {x.shape[-1]}, expected {dim} (shape {tuple(x.shape)})"
            )

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        self._check(obs, self.obs_dim, "observation")
        return (obs - self.obs_center) / self.obs_scale

    def denormalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        self._check(obs, self.obs_dim, "observation")
        return obs * self.obs_scale + self.obs_center

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        self._check(action, self.action_dim, "action")
        return (action - self.action_center) / self.action_scale

    def denormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        self._check(action, self.action_dim, "action")
        return action * self.action_scale + self.action_center

    def clip_action(self, action: torch.Tensor) -> torch.Tensor:
        """Clip an env-unit action to the action box."""
        self._check(action, self.action_dim, "action")
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def extra_repr(self) -> str:
        return f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, eps={self.eps}"
