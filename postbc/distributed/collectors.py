"""One constructor for the finetuners' collectors: TorchRL's ``Collector`` here, or its ``RayCollector``.

``make_collector(env_fn, policy, frames_per_batch=..., backend="ray", num_collectors=2)`` starts
``num_collectors`` remote TorchRL collectors (one Ray actor with one CPU each, each with its own env from
``env_fn``) and returns TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`, which yields
their batches concatenated (``sync=True``). After each update the training loop calls
``collector.update_policy_weights_()`` and TorchRL's Ray weight-sync scheme sends the policy's
parameters *and buffers* to every remote copy. Each remote env factory seeds that worker's torch RNG
(``seed + 1000 * i``) before it builds the env, so the workers' exploration noise is independent.

``backend="local"`` returns a plain ``Collector`` (``num_collectors`` must then be 1; batch envs with
``SerialEnv`` instead). The frozen pretrained policy inside a noise-action env
(:class:`~postbc.transforms.noise_to_action.NoiseToAction`) travels with ``env_fn`` and is never synced.

Example (no Ray needed):
    >>> from torchrl.envs import GymEnv
    >>> from torchrl.envs.utils import RandomPolicy
    >>> env_fn = lambda: GymEnv("Pendulum-v1")
    >>> collector = make_collector(env_fn, RandomPolicy(env_fn().action_spec), frames_per_batch=8)
    >>> next(iter(collector)).shape
    torch.Size([8])
    >>> collector.shutdown()
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

BACKENDS = ("local", "ray")


def _seeded_env(env_fn: Callable, seed: int):
    """``env_fn()`` after seeding this process's torch RNG (runs in the remote worker that builds the env)."""
    torch.manual_seed(int(seed))
    return env_fn()


def make_collector(
    env_fn,
    policy,
    *,
    frames_per_batch: int,
    backend: str = "local",
    num_collectors: int = 1,
    seed: int | None = 0,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    ray_init_config: dict[str, Any] | None = None,
    memory: int = 1024**3,
    policy_device: torch.device | str | None = None,
):
    """A TorchRL collector of ``frames_per_batch`` frames per batch (all collectors together), endless.

    Args:
        env_fn: an env, or (required for Ray) a picklable callable returning one.
        policy: the behaviour policy (a ``TensorDictModuleBase``); its parameters and buffers are the
            weights that ``update_policy_weights_()`` sends.
        backend: "local" (``Collector`` in this process) or "ray" (``RayCollector``).
        num_collectors: Ray only: remote collectors, one env and one CPU each; ``frames_per_batch`` must divide.
        seed: envs get ``set_seed(seed)`` (Ray: TorchRL offsets it per collector); Ray workers' torch RNGs
            ``seed + 1000 * i``; ``None`` (local only): the env is left as it was seeded.
        exploration_type: the collectors' exploration mode.
        ray_init_config: ``ray.init`` keywords when this call starts Ray (default: a local Ray with
            ``num_collectors`` CPUs, no dashboard); an initialized Ray is used as it is.
        memory: Ray only: the memory each remote collector reserves (bytes).
        policy_device: local only: where the policy runs (``Collector(policy_device=..., env_device=...,
            storing_device=...)``: the env stays on its own device, the CPU for postbc's envs, the collector moves
            the data across and stores the batch on ``policy_device``); ``None``: TorchRL's default (no move).
    """
    if backend not in BACKENDS:
        raise ValueError(f"make_collector: backend must be one of {BACKENDS}, got {backend!r}")
    kwargs = {"exploration_type": exploration_type, "auto_register_policy_transforms": False}
    if policy_device is not None and backend != "local":
        raise ValueError("make_collector: policy_device is for backend='local' (remote collectors run on the CPU)")
    if backend == "local":
        if num_collectors != 1:
            raise ValueError("make_collector: backend='local' runs one collector; batch the env (SerialEnv) instead")
        if policy_device is not None:
            env_device = env_fn.device if isinstance(env_fn, EnvBase) and env_fn.device is not None else "cpu"
            kwargs.update(policy_device=policy_device, env_device=env_device, storing_device=policy_device)
        if isinstance(env_fn, EnvBase):  # seeded before the collector's first reset: its first episode is seeded too
            if seed is not None:
                env_fn.set_seed(int(seed))
            return Collector(env_fn, policy, frames_per_batch=int(frames_per_batch), total_frames=-1, **kwargs)
        collector = Collector(env_fn, policy, frames_per_batch=int(frames_per_batch), total_frames=-1, **kwargs)
        if seed is not None:
            collector.set_seed(int(seed))
        return collector
    if seed is None:
        raise ValueError("make_collector(backend='ray'): give a seed (TorchRL offsets it per remote collector)")
    if not callable(env_fn) or hasattr(env_fn, "rollout"):
        raise TypeError("make_collector(backend='ray'): give env_fn as a picklable callable that builds the env")
    if frames_per_batch % num_collectors:
        raise ValueError(f"make_collector: frames_per_batch={frames_per_batch} does not split over {num_collectors}")
    from torchrl.collectors.distributed import RayCollector

    init = ray_init_config or {"num_cpus": num_collectors, "include_dashboard": False, "log_to_driver": False}
    collector = RayCollector(
        [functools.partial(_seeded_env, env_fn, seed + 1000 * i) for i in range(num_collectors)],
        policy,
        frames_per_batch=int(frames_per_batch),
        total_frames=2**62,  # endless: RayCollector stops at once on TorchRL's usual -1
        sync=True,
        collector_kwargs=kwargs,
        remote_configs={"num_cpus": 1, "memory": int(memory)},
        ray_init_config=init,
    )
    collector.set_seed(int(seed))
    collector.update_policy_weights_()  # the remote copies start from the policy's current weights
    return collector
