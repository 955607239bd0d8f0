"""The behaviour policies of the DSRL loop (:mod:`postbc.train.finetune_dsrl`): DSRL's warm-up noise, then the actor.

:class:`GaussianNoisePolicy` plays the pretrained policy through a
:class:`~postbc.transforms.noise_to_action.NoiseToAction` env (``w ~ N(0, I)`` clipped to the noise box);
``_BehaviourPolicy`` is what the collector runs: that warm-up policy while its switch is on, then the actor.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from postbc import keys


class GaussianNoisePolicy(TensorDictModuleBase):
    """DSRL's warm-up policy: ``w ~ N(0, I)`` of size ``noise_dim``, clipped to ``[-b, b]``.

    With ``unit_box`` it writes ``w / b`` (the action of a ``NoiseToAction(..., unit_box=True)`` env).

    Through :class:`~postbc.transforms.noise_to_action.NoiseToAction` this plays the pretrained
    policy itself (up to the clip). Draws from ``generator`` if given, else from the global RNG.

    Keys read: ``observation_key`` (for the batch shape). Keys written: ``action_key`` ``[*B, noise_dim]``.

    >>> from tensordict import TensorDict
    >>> td = GaussianNoisePolicy(6, noise_bound=1.5)(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))
    >>> td["action"].shape, bool(td["action"].abs().max() <= 1.5)
    (torch.Size([4, 6]), True)
    """

    def __init__(
        self,
        noise_dim: int,
        *,
        noise_bound: float = 1.5,
        unit_box: bool = False,
        generator: torch.Generator | None = None,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
    ) -> None:
        super().__init__()
        self.noise_dim, self.noise_bound, self.generator = int(noise_dim), float(noise_bound), generator
        self.unit_box = bool(unit_box)
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys, self.out_keys = [observation_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        shape = (*tensordict.batch_size, self.noise_dim)  # (*B, H*A)
        draw_on = obs.device if self.generator is None else self.generator.device  # the generator's own device
        w = torch.randn(shape, generator=self.generator, device=draw_on, dtype=obs.dtype).to(obs.device)
        w = w.clamp(-self.noise_bound, self.noise_bound)
        return tensordict.set(self.action_key, w / self.noise_bound if self.unit_box else w)


class _BehaviourPolicy(TensorDictModuleBase):
    """Warm-up policy while ``warmup`` is True, then the actor; writes only the action key.

    Only the action is written (not the actor's loc/scale/log-prob), so warm-up and actor batches
    have the same keys in the replay buffer. The switch is a buffer, so remote collectors receive it
    with the actor's weights (``update_policy_weights_()`` sends parameters and buffers).
    """

    def __init__(self, actor, warmup_policy, action_key: NestedKey = keys.ACTION) -> None:
        super().__init__()
        self.actor, self.warmup_policy, self.action_key = actor, warmup_policy, action_key
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *getattr(warmup_policy, "in_keys", [])]))
        self.out_keys = [action_key]
        self.register_buffer("warmup_flag", torch.ones((), dtype=torch.bool))

    @property
    def warmup(self) -> bool:
        return bool(self.warmup_flag)

    @warmup.setter
    def warmup(self, value: bool) -> None:
        self.warmup_flag.fill_(bool(value))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        source = self.warmup_policy if self.warmup else self.actor
        out = source(tensordict.select(*self.in_keys, strict=False).copy())
        return tensordict.set(self.action_key, out.get(self.action_key))
