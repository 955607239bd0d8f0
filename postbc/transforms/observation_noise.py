"""Gaussian observation noise, one class for both sides: an env's observations and a replay buffer's samples.

``ObservationNoise(std)`` adds ``N(0, std^2)`` (per entry, in the units of the key) to ``in_keys``; ``std`` is one
float for every entry or one per entry of the last dimension (observations that mix units, e.g. Push-T's pixels and
radians):

- appended to an env, at every reset and step: a perturbation at execution time (sensor noise), the
  setting in which how a chunk policy is executed (open loop, receding horizon, temporal ensembling,
  SGAC) starts to matter;
- on a replay buffer (``transform=``), at every sample: training-time noise on the conditioning
  observation. With the same ``std`` at execution, this pair is Gaussian smoothing with
  execution-time noise (Block et al. 2023): :func:`smoothing_pair` builds the two from one ``std``.

Draws come from the transform's own generator (``seed``), so an env's noise is reproducible and
independent of the global RNG that policies sample from. ``("next", key)`` in a rollout is the noised
next observation, the one the policy sees at the next step.

Example:
    >>> from torchrl.envs import GymEnv
    >>> env = GymEnv("Pendulum-v1").append_transform(ObservationNoise(0.1, seed=0))
    >>> _ = env.set_seed(0)
    >>> clean = GymEnv("Pendulum-v1")
    >>> _ = clean.set_seed(0)
    >>> noisy_obs, clean_obs = env.reset()["observation"], clean.reset()["observation"]
    >>> bool((noisy_obs - clean_obs).abs().max() > 0), bool((noisy_obs - clean_obs).abs().max() < 1)
    (True, True)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import ObservationTransform

from postbc import keys


class ObservationNoise(ObservationTransform):
    """Add ``N(0, std^2)`` to ``in_keys`` (default "observation") at every reset and step, or buffer sample.

    Args:
        std: the noise's standard deviation (>= 0; 0 is the identity): one float for every entry, or a sequence
            with one per entry of the observation's last dimension.
        in_keys: the keys to noise (their specs are unchanged: the noise is unbounded, so a bounded spec
            may be left).
        seed: seeds the transform's generator (None: a random seed from the global RNG).
    """

    def __init__(
        self, std: float | Sequence[float], *, in_keys: Sequence[NestedKey] | None = None, seed: int | None = None
    ) -> None:
        values = [float(v) for v in std] if isinstance(std, Sequence) else [float(std)]
        if not values or not all(v >= 0 for v in values):
            raise ValueError(f"ObservationNoise: std must be >= 0 (a float or a non-empty sequence), got {std}")
        in_keys = [keys.OBSERVATION] if in_keys is None else list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.std = tuple(values) if isinstance(std, Sequence) else values[0]
        self._active = any(v > 0 for v in values)  # std 0 everywhere: the identity
        self._std_entries = torch.tensor(values) if isinstance(std, Sequence) else None  # (D,), once
        self.seed = int(torch.randint(2**31 - 1, ()).item()) if seed is None else int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        if not self._active:
            return observation
        std = self.std
        if self._std_entries is not None:
            if self._std_entries.shape[0] != observation.shape[-1]:
                raise ValueError(f"ObservationNoise: {self._std_entries.shape[0]} stds for an observation of shape "
                                 f"{tuple(observation.shape)} (one per entry of the last dimension)")  # fmt: skip
            std = self._std_entries.to(observation.device, observation.dtype)
        noise = torch.randn(observation.shape, generator=self.generator, dtype=observation.dtype)
        return observation + std * noise.to(observation.device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def state_dict(self, *args, **kwargs):
        out = super().state_dict(*args, **kwargs)
        out["generator_state"] = self.generator.get_state()
        return out

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        state_dict = dict(state_dict)
        gen = state_dict.pop("generator_state", None)
        if gen is not None:
            self.generator.set_state(gen)
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(std={self.std}, in_keys={self.in_keys}, seed={self.seed})"


def smoothing_pair(
    std: float | Sequence[float], *, seed: int = 0, in_keys: Sequence[NestedKey] | None = None
) -> tuple[ObservationNoise, ObservationNoise]:
    """``(buffer_transform, env_transform)``: one ``std`` for training-time and execution-time observation noise.

    The two have separate generators (``seed`` and ``seed + 1``), so training and execution draws are
    independent. Chunked demo rows noise their conditioning observation only (the targets are actions).

    >>> train, run = smoothing_pair(0.05)
    >>> train.std == run.std, train.seed != run.seed
    (True, True)
    """
    return (ObservationNoise(std, in_keys=in_keys, seed=seed), ObservationNoise(std, in_keys=in_keys, seed=seed + 1))
