"""The recipe config's entry check: :func:`check_config` types and validates a composed config before any work.

The checks themselves live in the schema (:mod:`postbc.pipeline.schema`): the types in its fields, the
allowed words in their ``Literal`` annotations, the ranges in every group's ``__post_init__`` and the checks
across groups in :class:`~postbc.pipeline.schema.RecipeConfig`'s. This module holds the entry point, the
deprecated aliases (:data:`~postbc.pipeline.schema.RENAMED`), the device rule and the readers the stages share.

Example:
    >>> from omegaconf import OmegaConf
    >>> task_name(OmegaConf.create({"env": {"task": "push-v3"}})), as_list("bc")
    ('metaworld/push-v3', ['bc'])
"""

from __future__ import annotations

import copy
import warnings
from typing import get_args

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from postbc.pipeline.schema import (
    EPISODE_LIMIT,
    RENAMED,
    Family,
    FinetuneMethod,
    PretrainMethod,
    build,
    typed_config,
)

PRETRAIN_METHODS = get_args(PretrainMethod)  # scratch: no pretraining (only with finetune.method=sac)
FINETUNE_METHODS = get_args(FinetuneMethod)  # sac: from scratch
FAMILIES = get_args(Family)
MW_EPISODE_LIMIT = EPISODE_LIMIT  # deprecated name (it serves every benchmark, not only Meta-World)
__all__ = ["EPISODE_LIMIT", "FAMILIES", "FINETUNE_METHODS", "PRETRAIN_METHODS", "as_list", "check_config",
           "obs_noise_std", "run_device", "task_name"]  # fmt: skip


def task_name(cfg) -> str:
    """The env of ``env.task``: a Meta-World task name ("push-v3") or any full env name ("robosuite/lift")."""
    return cfg.env.task if "/" in cfg.env.task else f"metaworld/{cfg.env.task}"


def as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) or OmegaConf.is_list(x) else [x]


def check_config(cfg) -> DictConfig:
    """The config typed and validated up front, every message naming its key; returns the typed config.

    Types and key names come from the schema (:func:`~postbc.pipeline.schema.typed_config`); a deprecated key
    (:data:`~postbc.pipeline.schema.RENAMED`) given a value moves it to its new key(s) with a
    ``DeprecationWarning``; then the schema's dataclasses are built (:func:`~postbc.pipeline.schema.build`),
    which runs every range and cross-group check. Nothing is created on disk. Raises ``ValueError``.
    """
    cfg = typed_config(cfg)
    moved = {}
    for old, new in RENAMED.items():
        value = OmegaConf.select(cfg, old)
        if value is None:
            continue
        warnings.warn(f"config key {old} is deprecated: use {' and '.join(new)} (set to {value!r} here)",
                      DeprecationWarning, stacklevel=2)  # fmt: skip
        if not moved:
            cfg = copy.deepcopy(cfg)  # the caller's config stays as it was
        for key in new:
            OmegaConf.update(cfg, key, value, merge=False)
            moved[key] = old
        OmegaConf.update(cfg, old, None, merge=False)
    try:
        build(cfg)
    except ValueError as e:
        key = str(e).split(":", 1)[0]
        if key in moved:
            raise ValueError(f"{e} (set by the deprecated key {moved[key]})") from e
        raise
    remote = cfg.finetune.method in ("dsrl", "dsrl_na", "sac") and cfg.finetune.dsrl.collector_backend == "ray"
    if remote and run_device(cfg) is not None:
        raise ValueError(f"device: {cfg.device!r} is {run_device(cfg)} here, but finetune.dsrl.collector_backend=ray "
                         "collects and trains on the CPU's remote collectors; set device=cpu")  # fmt: skip
    return cfg


def run_device(cfg) -> torch.device | None:
    """The ``device=`` the library entry points get from ``device``: None (where modules are built, the CPU) for cpu.

    ``auto`` is cuda where ``torch.cuda.is_available()``, else cpu; cpu gives ``None``, so a CPU run calls the
    library exactly as before the key existed (the same numbers, bit for bit, and the same stage cache keys).

    >>> from omegaconf import OmegaConf
    >>> run_device(OmegaConf.create({"device": "cpu"})) is None
    True
    """
    name = str(cfg.device)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    return None if device.type == "cpu" else device


def obs_noise_std(cfg) -> float | tuple[float, ...] | None:
    """``pretrain.obs_noise_std`` as ObservationNoise takes it (a float or one per observation entry); None if all 0."""
    value = cfg.pretrain.obs_noise_std
    per_entry = isinstance(value, ListConfig | list | tuple)
    values = tuple(float(v) for v in value) if per_entry else (float(value),)
    if not all(v >= 0 for v in values):  # NaN fails too
        raise ValueError(f"pretrain.obs_noise_std: every std must be >= 0, got {value}")
    if not any(v > 0 for v in values):
        return None
    return values if per_entry else values[0]
