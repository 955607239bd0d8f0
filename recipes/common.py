"""Shared recipe helpers: run directories, provenance, stage caching, atomic writes, statistics and plots.

Recipes (and the benchmarks built on them) own configs; this module only takes plain Python values,
so it is importable without Hydra.

* :func:`make_run_dir` writes the resolved config, the git commit and the seeds of a run.
* :class:`StageCache` keys a stage's output (demos, ensemble annotations, checkpoints) by a hash of the
  inputs that determine it; a stage is recomputed only when those inputs change.
* :func:`atomic_write_text` / :func:`atomic_save`: write to a temp file in the same folder, then
  ``os.replace`` (a killed process never leaves a half-written file behind).
* the statistics (IQM, bootstrap CIs, AUC, steps to threshold) live in :mod:`postbc.metrics`; they are
  re-exported here for the recipes.
* :func:`plot_curves`: success vs env steps, mean and 95% CI over seeds, one line per method.
* :class:`SparseSuccessReward`: the -1 / 0 success reward of DSRL and PostBC per base-env step (TorchRL's
  ``SuccessReward`` shifted by -1).
* :func:`stream_seed`: the seed of one named random stream of a run (training envs, evaluation, ...).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data import TensorSpec, Unbounded
from torchrl.envs.transforms import SuccessReward

from postbc import keys
from postbc.files import atomic_write
from postbc.metrics import curve_auc, iqm, ratio_ci, steps_to_threshold, stratified_bootstrap_ci  # noqa: F401

# ------------------------------------------------------------------------------ atomic files


SEED_STREAMS = {"finetune_env": 1_000, "eval": 10_000, "pass_at_k": 20_000, "obs_noise": 40_000,
                "exploration": 50_000}  # offsets from a seed


def stream_seed(stream: str, seed: int) -> int:
    """The seed of a run's named random stream: the run seed plus the stream's offset in :data:`SEED_STREAMS`.

    Streams never overlap for run seeds below 1000, so the finetuning envs, the held-out evaluation and the
    pass@k rollouts of one run draw independent configurations and noise.

    Example:
        >>> stream_seed("eval", 3)
        10003
    """
    if stream not in SEED_STREAMS:
        raise KeyError(f"stream_seed: unknown stream {stream!r}; one of {sorted(SEED_STREAMS)}")
    return SEED_STREAMS[stream] + int(seed)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`postbc.files.atomic_write`)."""
    return atomic_write(path, lambda f: f.write(text), binary=False)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=1, default=_json_default))


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` atomically (:func:`postbc.train.checkpoint.save_checkpoint`)."""
    from postbc.train.checkpoint import save_checkpoint

    save_checkpoint(obj, path)
    return Path(path)


def _json_default(x):
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if torch.is_tensor(x):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


# ------------------------------------------------------------------------------ provenance


def git_commit(repo: str | os.PathLike | None = None) -> str:
    """``git rev-parse HEAD`` of ``repo`` (default: this file's repository), or "unknown"."""
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


RESUME_IGNORED = ("resume", "resume_force", "progress", "threads")  # settings a resume may change


def config_diff(old_yaml: str, new_yaml: str, ignore: Sequence[str] = RESUME_IGNORED) -> list[str]:
    r"""``"key: old -> new"`` for every dotted key whose value differs between two resolved configs.

    >>> config_diff("a: 1\nb: {c: 2}\nprogress: true", "a: 1\nb: {c: 3}\nprogress: false")
    ['b.c: 2 -> 3']
    """
    import yaml

    def flat(tree, prefix=""):
        if isinstance(tree, dict):
            out = {}
            for k, v in tree.items():
                out.update(flat(v, f"{prefix}{k}."))
            return out
        return {prefix[:-1]: tree}

    old, new = flat(yaml.safe_load(old_yaml) or {}), flat(yaml.safe_load(new_yaml) or {})
    missing = object()
    return [f"{k}: {old.get(k, '<absent>')} -> {new.get(k, '<absent>')}" for k in sorted(set(old) | set(new))
            if k not in ignore and old.get(k, missing) != new.get(k, missing)]  # fmt: skip


def make_run_dir(
    root: str | os.PathLike,
    *,
    config_yaml: str,
    seeds: Sequence[int],
    resume: bool,
    extra: Mapping | None = None,
    force: bool = False,
) -> Path:
    """Create (or, with ``resume``, reuse) ``root`` and record ``config.yaml``, ``commit.txt``, ``seeds.json``.

    Raises FileExistsError if ``root`` already holds a ``config.yaml`` and ``resume`` is False (a finished or
    started run is never silently overwritten), and ValueError, listing the differences, if ``resume`` is True
    but the run's stored config differs from ``config_yaml`` (its results would mix two configs) unless
    ``force``. Either refusal leaves ``root`` untouched.
    """
    root = Path(root)
    if not resume and (root / "config.yaml").exists():
        raise FileExistsError(f"{root} already holds a run; pass resume=true or choose another run_dir")
    if resume and (root / "config.yaml").exists() and not force:
        diff = config_diff((root / "config.yaml").read_text(), config_yaml)
        if diff:
            raise ValueError(f"{root}: resume=true, but the config differs from the run's config.yaml:\n  "
                             + "\n  ".join(diff) + "\npass resume_force=true to continue anyway")  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "config.yaml", config_yaml)
    atomic_write_text(root / "commit.txt", git_commit() + "\n")
    atomic_write_json(root / "seeds.json", {"seeds": list(seeds), **dict(extra or {})})
    return root


def stable_hash(inputs: Mapping[str, Any], length: int = 12) -> str:
    """A short sha256 of the canonical JSON of ``inputs`` (sorted keys)."""
    blob = json.dumps(inputs, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()[:length]


class StageCache:
    """Stage outputs on disk under ``root/<stage>/<hash of inputs>/``, reused when the inputs match.

    ``get(stage, inputs, build, save, load)``: if ``<dir>/DONE`` exists, return ``load(dir)``; else
    ``obj = build()``, ``save(obj, dir)``, write ``inputs.json`` and then ``DONE`` (the marker is written
    last, so a stage killed half-way is rebuilt, never half-loaded).

    Two processes never build the same stage twice: the builder holds an exclusive ``flock`` on
    ``<dir>/CLAIM`` (which records its pid, host and start time), and a second process blocks on it,
    then finds ``DONE`` and loads. The kernel releases the lock when its owner dies, ``kill -9``
    included, so a dead builder never blocks a later resume (an ``O_EXCL`` claim file would need
    a liveness check with a race between two processes breaking the same stale claim).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def dir(self, stage: str, inputs: Mapping[str, Any]) -> Path:
        return self.root / stage / stable_hash(inputs)

    def has(self, stage: str, inputs: Mapping[str, Any]) -> bool:
        return (self.dir(stage, inputs) / "DONE").exists()

    def get(
        self,
        stage: str,
        inputs: Mapping[str, Any],
        build: Callable[[], Any],
        save: Callable[[Any, Path], None],
        load: Callable[[Path], Any],
    ) -> tuple[Any, bool]:
        """Returns ``(obj, hit)``; ``hit`` is True when the stage was loaded from disk."""
        d = self.dir(stage, inputs)
        if (d / "DONE").exists():
            return load(d), True
        d.mkdir(parents=True, exist_ok=True)
        with open(d / "CLAIM", "a+") as claim:
            fcntl.flock(claim, fcntl.LOCK_EX)  # blocks while another process builds this stage
            try:
                if (d / "DONE").exists():  # built by the process we waited for
                    return load(d), True
                claim.seek(0)
                claim.truncate()
                json.dump({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}, claim)
                claim.flush()
                obj = build()
                save(obj, d)
                atomic_write_json(d / "inputs.json", dict(inputs))
                atomic_write_text(d / "DONE", "")
                return obj, False
            finally:
                fcntl.flock(claim, fcntl.LOCK_UN)


# ------------------------------------------------------------------------------ env reward


class SparseSuccessReward(SuccessReward):
    """The -1 / 0 success reward of DSRL and PostBC per base-env step: TorchRL's ``SuccessReward`` minus 1.

    TorchRL's transform writes ``1`` at success and ``0`` otherwise; this one writes ``success - 1``. Its
    reward spec stays ``Unbounded``: TorchRL 0.14's ``RewardScaling`` (the recipes' reward scale, and the
    obvious way to shift ``SuccessReward`` by -1) cannot transform the ``Bounded`` spec that
    ``SuccessReward`` declares. Append it before :class:`~postbc.transforms.ExecuteChunk` so that it sees
    every sub-step.
    Keys read: ("next", ``success_key``); written: ("next", ``reward_key``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"success": torch.tensor([[True], [False]])}, batch_size=[2])
        >>> SparseSuccessReward()(td)["reward"].squeeze(-1).tolist()
        [0.0, -1.0]
    """

    def __init__(self, success_key=keys.SUCCESS, reward_key=keys.REWARD) -> None:
        super().__init__(success_key, reward_key, scale=1.0)

    def _apply_transform(self, success: torch.Tensor) -> torch.Tensor:
        return super()._apply_transform(success) - 1.0

    def transform_reward_spec(self, reward_spec: TensorSpec) -> TensorSpec:
        reward_spec = super().transform_reward_spec(reward_spec)  # shape and dtype of the success entry
        key = self.out_keys[0]
        leaf = reward_spec[key]
        reward_spec[key] = Unbounded(shape=leaf.shape, device=leaf.device, dtype=leaf.dtype)
        return reward_spec


# ------------------------------------------------------------------------------ statistics


# ------------------------------------------------------------------------------ tables and plots


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A GitHub markdown table of ``rows`` (floats with 3 digits)."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _draw_curves(ax, curves: Mapping[str, Sequence[Sequence[Mapping[str, float]]]], title: str) -> None:
    """One line per method on ``ax``: mean over seeds and a 95% band (normal approx.)."""
    for method, runs in curves.items():
        runs = [r for r in runs if r]
        if not runs:
            continue
        grid = np.unique(np.concatenate([[p["env_steps"] for p in r] for r in runs]).astype(float))
        ys = np.stack(
            [np.interp(grid, [p["env_steps"] for p in r], [p["success_rate"] for p in r]) for r in runs]
        )  # (seeds, T)
        mean = ys.mean(0)
        half = 1.96 * ys.std(0, ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros_like(mean)
        ax.plot(grid, mean, label=f"{method} (n={len(runs)})")
        ax.fill_between(grid, np.clip(mean - half, 0, 1), np.clip(mean + half, 0, 1), alpha=0.2)
    ax.set_xlabel("finetuning env steps")
    ax.set_ylabel("success rate (held-out configs)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)


def plot_curves(
    curves: Mapping[str, Sequence[Sequence[Mapping[str, float]]]], path: str | os.PathLike, *, title: str = ""
) -> Path | None:
    """Success vs env steps: mean and 95% CI (normal approx. over seeds), one line per method.

    ``curves``: method -> one curve per seed (lists of {"env_steps", "success_rate"}); seeds are
    interpolated onto the union of their x values. Returns the PNG path (None without matplotlib).
    """
    return plot_curve_panels({title: curves}, path)


def plot_curve_panels(
    panels: Mapping[str, Mapping[str, Sequence[Sequence[Mapping[str, float]]]]], path: str | os.PathLike
) -> Path | None:
    """Several :func:`plot_curves` panels side by side in one PNG: ``{panel title: curves}``."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels.items(), strict=True):
        _draw_curves(ax, curves, title)
    fig.tight_layout()
    path = atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    return path
