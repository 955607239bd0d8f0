r"""Run directories and their provenance: the resolved config, the git commit and the seeds of a run.

A resumed run must carry the config it started with (:func:`config_diff` names the keys that differ).

Example:
    >>> import tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp()) / "run"
    >>> _ = make_run_dir(root, config_yaml="a: 1\n", seeds=[0, 1], resume=False)
    >>> sorted(p.name for p in root.iterdir())
    ['commit.txt', 'config.yaml', 'seeds.json']
    >>> make_run_dir(root, config_yaml="a: 2\n", seeds=[0, 1], resume=True)
    Traceback (most recent call last):
    ...
    ValueError: ...
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from postbc.files import atomic_write_json, atomic_write_text


def git_commit(repo: str | os.PathLike | None = None) -> str:
    """``git rev-parse HEAD`` of ``repo`` (default: this file's repository), or "unknown"."""
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


RESUME_IGNORED = ("resume", "resume_force", "progress", "threads", "device")  # settings a resume may change


def config_diff(
    old_yaml: str, new_yaml: str, ignore: Sequence[str] = RESUME_IGNORED, upgrade: Callable | None = None
) -> list[str]:
    r"""``"key: old -> new"`` for every dotted key whose value differs between two resolved configs.

    ``upgrade`` maps the old config's ``{dotted key: value}`` to today's keys first (renamed keys, new defaults).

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
    if upgrade is not None:
        old = upgrade(old)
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
    upgrade: Callable | None = None,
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
        diff = config_diff((root / "config.yaml").read_text(), config_yaml, upgrade=upgrade)
        if diff:
            raise ValueError(f"{root}: resume=true, but the config differs from the run's config.yaml:\n  "
                             + "\n  ".join(diff) + "\npass resume_force=true to continue anyway")  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "config.yaml", config_yaml)
    atomic_write_text(root / "commit.txt", git_commit() + "\n")
    atomic_write_json(root / "seeds.json", {"seeds": list(seeds), **dict(extra or {})})
    return root
