"""Stage 1, the demos: the scripted expert's on the "demo" pool, or a draw from the user's file, cached.

:func:`demo_inputs` is the stage's key and part of every later stage's; :func:`fit_normalizer` fits the one
normalizer every pretraining method of a seed shares.

Example:
    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.create({"env": {"task": "push-v3", "max_episode_steps": 150},
    ...                         "demos": {"source": None, "num": 5, "noise_std": 0.3, "only_success": True}})
    >>> demo_inputs(cfg, 0)
    {'task': 'push-v3', 'num': 5, 'noise_std': 0.3, 'only_success': True, 'max_episode_steps': 150, 'seed': 0}
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import torch

from postbc import keys
from postbc.data import Normalizer, collect_demos, episode_successes, load_demos, save_demos, select_episodes
from postbc.data.formats import read_demos
from postbc.envs import make_env, make_expert
from postbc.pipeline.cache import StageCache
from postbc.pipeline.config_checks import task_name
from postbc.pipeline.envs import action_spec, make_base_env


def demo_inputs(cfg, seed: int) -> dict:
    """What the seed's demos are made of, the key of the demo stage and part of every later stage's key: the
    file draw's inputs (its fingerprint, filter key, observation keys, draw) with ``demos.source``, else the
    scripted expert's."""
    return file_demo_inputs(cfg, seed) if cfg.demos.source is not None else expert_demo_inputs(cfg, seed)


def expert_demo_inputs(cfg, seed: int) -> dict:
    d = cfg.demos
    return {"task": cfg.env.task, "num": int(d.num), "noise_std": float(d.noise_std),
            "only_success": bool(d.only_success), "max_episode_steps": int(cfg.env.max_episode_steps),
            "seed": int(seed)}  # fmt: skip


def demo_stage(cfg, seed: int, cache: StageCache):
    """Successful noisy-expert demos on the "demo" pool; ``seed`` shuffles which configurations are drawn.

    With ``demos.source`` the demos come from that file instead (:func:`file_demo_stage`).
    """
    if cfg.demos.source is not None:
        return file_demo_stage(cfg, seed, cache)

    def build():
        env = make_base_env(cfg, "demo", seed, reward=False)
        expert = make_expert(task_name(cfg), noise_std=float(cfg.demos.noise_std), seed=seed)
        return collect_demos(env, expert, int(cfg.demos.num), seed=seed, only_success=bool(cfg.demos.only_success),
                             progress=bool(cfg.progress))  # fmt: skip

    def save(demos, d: Path):
        save_demos(demos, d / "demos", metadata=expert_demo_inputs(cfg, seed), overwrite=True)

    demos, _ = cache.get("demos", expert_demo_inputs(cfg, seed), build, save, lambda d: load_demos(d / "demos"))
    return demos


def file_demo_inputs(cfg, seed: int) -> dict:
    d = cfg.demos
    return {"source": str(Path(d.source).resolve()), "fingerprint": source_fingerprint(d.source),
            "format": d.format, "observation_keys": None if d.observation_keys is None else list(d.observation_keys),
            "filter_key": d.filter_key, "num": int(d.num), "only_success": bool(d.only_success),
            "task": cfg.env.task, "seed": int(seed)}  # fmt: skip


def file_demo_stage(cfg, seed: int, cache: StageCache):
    """``demos.num`` episodes of the user's file ``demos.source``, drawn without replacement by ``seed``.

    With ``demos.only_success`` and a success record in the file, only successful episodes are drawn.
    The file's observation and action sizes must match ``env.task``'s, which finetunes and evaluates.
    """
    d = cfg.demos
    inputs = file_demo_inputs(cfg, seed)

    def build():
        options = {} if d.filter_key is None else {"filter_key": d.filter_key}
        if d.observation_keys is not None:
            options["observation_keys"] = list(d.observation_keys)
        demos = read_demos(d.source, format=d.format, **options)
        check_demo_sizes(cfg, demos, d.source)
        episodes = torch.unique(demos[keys.EPISODE])
        if d.only_success and (keys.NEXT, keys.SUCCESS) in demos.keys(True):
            episodes = episode_successes(demos).nonzero().reshape(-1)
        if len(episodes) < int(d.num):
            raise ValueError(f"demos.source {d.source}: {len(episodes)} {'successful ' if d.only_success else ''}"
                             f"episodes, demos.num={int(d.num)} asked")  # fmt: skip
        order = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(int(seed)))[: int(d.num)]
        return select_episodes(demos, episodes[order].tolist())

    def save(demos, path: Path):
        save_demos(demos, path / "demos", metadata=inputs, overwrite=True)

    demos, _ = cache.get("demos", inputs, build, save, lambda p: load_demos(p / "demos"))
    return demos


def source_fingerprint(source) -> str:
    """A hash of a demo file's (or every file of a demo folder's) bytes, so that an edited file is read again.

    Every stage's key holds it, so it is computed once per process for each state of the files (their paths,
    sizes and modification times): a large file is read once, not once per stage and method.
    """
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"demos.source: {path} does not exist")
    files = sorted(p for p in ([path] if path.is_file() else path.rglob("*")) if p.is_file())
    state = tuple((str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns) for f in files)
    return _fingerprint(str(path.resolve()), state)


@functools.lru_cache(maxsize=64)
def _fingerprint(root: str, state: tuple) -> str:
    """The hash of the files in ``state`` (``(path, size, mtime_ns)`` each) under ``root``, a file or a folder."""
    base = Path(root) if Path(root).is_dir() else Path(root).parent
    digest = hashlib.blake2b(digest_size=16)
    for file, _, _ in state:
        digest.update(str(Path(file).relative_to(base)).encode())
        digest.update(Path(file).read_bytes())
    return digest.hexdigest()


def check_demo_sizes(cfg, demos, source) -> None:
    """The demos' observation and action sizes against ``env.task``'s (the env that evaluates)."""
    env = make_env(task_name(cfg), seed=0, configs="demo")
    want = {"observation": int(env.observation_spec[keys.OBSERVATION].shape[-1]),
            "action": int(env.action_spec.shape[-1])}  # fmt: skip
    have = {"observation": int(demos[keys.OBSERVATION].shape[-1]), "action": int(demos[keys.ACTION].shape[-1])}
    if want != have:
        raise ValueError(f"demos.source {source}: sizes {have}, but env.task {task_name(cfg)} has {want}; "
                         "pick demos.observation_keys so that the observation matches the env's")  # fmt: skip



def fit_normalizer(cfg, demos) -> Normalizer:
    """One normalizer on the clean demos (action range from the env spec), shared by every method."""
    return Normalizer.fit(demos, action_spec=action_spec(task_name(cfg)))
