"""A grid of independent runs, in this process or as Ray tasks, resumable run by run.

A study (tasks x methods x seeds x ablations) is a list of :class:`Run`: a key (its result file's name)
and a picklable function with its keyword arguments, which returns a JSON-able dict. :func:`run_study`
executes the runs whose result file does not exist yet and writes each result the moment that run
finishes (atomically, by the driver alone), so

- a killed driver resumes: the same command again skips every finished run;
- a lost Ray worker (its process killed, its node gone) costs only its current run: Ray resubmits the
  task (``max_retries``) and the driver still writes the result once. A run that checkpoints (every
  postbc recipe does) continues from its checkpoint on the retry instead of starting over;
- no run is lost or written twice: a result file, once there, is never rewritten.

Backends: ``"local"`` (the default) runs the grid in this process, one run after the other; ``"ray"``
submits one Ray task per run with ``num_cpus=1`` each, on the Ray of ``address`` (``"auto"``: an
existing cluster, ``"ray://host:10001"``: a remote one) or, without an address, a local Ray that this
call starts with ``num_cpus`` CPUs (all of the machine's by default) and stops at the end. Each task
runs with one torch thread, as every study in this project does, so a run gives the same numbers in
either backend (same seeds, same code).

Example:
    >>> import tempfile
    >>> runs = [Run(f"seed{s}", pow, {"base": 2, "exp": s}) for s in range(3)]
    >>> out = run_study(runs, tempfile.mkdtemp(), progress=False)   # pow returns an int, wrapped as {"value": ...}
    >>> [out[k]["value"] for k in ("seed0", "seed1", "seed2")]
    [1, 2, 4]
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from postbc.files import atomic_write

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")
_KEY = re.compile(r"^[A-Za-z0-9_.=+-]+(/[A-Za-z0-9_.=+-]+)*$")


@dataclass(frozen=True)
class Run:
    """One run of a study: ``fn(**kwargs)`` returns a JSON-able dict, saved as ``<results_dir>/<key>.json``.

    ``key`` is a relative path of letters, digits and ``_ . = + -`` (``"/"`` makes subfolders), e.g.
    ``"push-v3/dsrl/d5_n0.3/seed0"``; ``fn`` must be importable by name (a module-level function) for Ray.
    """

    key: str
    fn: Callable[..., Any]
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not _KEY.match(self.key) or ".." in self.key.split("/"):
            raise ValueError(f"Run key {self.key!r}: use letters, digits, '_.=+-' and '/' between parts")


def result_path(results_dir: str | os.PathLike, key: str) -> Path:
    """Where the result of run ``key`` is written."""
    return Path(results_dir) / f"{key}.json"


def execute(fn: Callable[..., Any], kwargs: Mapping[str, Any], threads: int = 1) -> dict[str, Any]:
    """Run ``fn(**kwargs)`` with ``threads`` torch threads; a non-dict result is wrapped as ``{"value": ...}``.

    Adds "wall_s" (the run's wall time) and "pid" (the process that ran it) to the result.
    """
    torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    out = fn(**kwargs)
    out = dict(out) if isinstance(out, Mapping) else {"value": out}
    out.setdefault("wall_s", time.perf_counter() - t0)
    out.setdefault("pid", os.getpid())
    return out


def run_signature(run: Run) -> dict[str, Any]:
    """What a result file records of the run that wrote it: the function's import path and its arguments (as JSON
    writes them), so that a later study with other arguments under the same key is refused, not answered."""
    fn = run.fn
    name = f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"
    return {"fn": name, "kwargs": json.loads(json.dumps(dict(run.kwargs), default=str))}


def _write(results_dir, run: Run, result: dict[str, Any]) -> None:
    path = result_path(results_dir, run.key)
    path.parent.mkdir(parents=True, exist_ok=True)
    result = {**result, "study_run": run_signature(run)}
    atomic_write(path, lambda f: f.write(json.dumps(result, indent=1, default=str)), binary=False)


def read_result(results_dir: str | os.PathLike, run: Run) -> dict[str, Any]:
    """The finished result of ``run``, checked against it.

    Raises:
        ValueError: the file is not readable JSON (e.g. 0 bytes), or it was written by a run with another
            function or other arguments (both named); move the file away to rerun that run.
    """
    path = result_path(results_dir, run.key)
    try:
        result = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"run_study: {path}: not a readable result ({path.stat().st_size} bytes: {err}); move it "
                         "away to rerun that run") from err  # fmt: skip
    recorded, now = result.get("study_run"), run_signature(run)
    if recorded is not None and recorded != now:  # files of before the signature have none: taken as they are
        changed = [k for k in sorted(set(recorded["kwargs"]) | set(now["kwargs"]))
                   if recorded["kwargs"].get(k) != now["kwargs"].get(k)]  # fmt: skip
        what = [f"fn {recorded['fn']} -> {now['fn']}"] if recorded["fn"] != now["fn"] else []
        what += [f"{k}: {recorded['kwargs'].get(k)!r} -> {now['kwargs'].get(k)!r}" for k in changed]
        raise ValueError(f"run_study: {path} was written by another run under the key {run.key!r} ({'; '.join(what)}); "
                         "give the new run another key, or move the file away to rerun it")  # fmt: skip
    return result


def pending_runs(runs: Sequence[Run], results_dir: str | os.PathLike) -> list[Run]:
    """The runs of ``runs`` without a result file yet (checks that keys are unique, and that every existing result
    was written by the same run: :func:`read_result`)."""
    seen: set[str] = set()
    for run in runs:
        if run.key in seen:
            raise ValueError(f"run_study: the key {run.key!r} appears twice")
        seen.add(run.key)
    todo = []
    for run in runs:
        if result_path(results_dir, run.key).exists():
            read_result(results_dir, run)
        else:
            todo.append(run)
    return todo


def run_study(
    runs: Sequence[Run],
    results_dir: str | os.PathLike,
    *,
    backend: str = "local",
    address: str | None = None,
    num_cpus: int | None = None,
    max_retries: int = 3,
    threads: int = 1,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Execute the runs that have no result yet; returns every run's result (finished before or now).

    Args:
        runs: the grid; keys must be unique.
        results_dir: one ``<key>.json`` per finished run (the resume state: nothing else is needed).
        backend: "local" (in this process) or "ray" (one task per run, ``num_cpus=1`` each).
        address: Ray only: an existing cluster's address (``"auto"``, ``"ray://host:port"``); None starts
            a local Ray with ``num_cpus`` CPUs for this call (or joins the one this process already runs).
        num_cpus: Ray only, local Ray: its CPUs (None: the machine's).
        max_retries: Ray only: resubmissions of a run whose worker died (not of a run that raised).
        threads: torch threads per run (1: the studies' setting).
        progress: a tqdm bar over the runs.

    Raises:
        RuntimeError: after every other run has finished and been written, if some runs raised (their
            keys and errors listed; they have no result file, so the next call retries them).
    """
    if backend not in BACKENDS:
        raise ValueError(f"run_study: backend must be one of {BACKENDS}, got {backend!r}")
    todo = pending_runs(runs, results_dir)
    log.info("run_study: %d runs, %d finished before, %d to run (%s)", len(runs), len(runs) - len(todo), len(todo),
             backend)  # fmt: skip
    failures: dict[str, str] = {}
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc="study", disable=not progress, dynamic_ncols=True)
    if backend == "local":
        for run in todo:
            try:
                _write(results_dir, run, execute(run.fn, run.kwargs, threads))
            except Exception as err:  # noqa: BLE001 - one run's failure must not lose the others
                log.exception("run_study: run %s failed", run.key)
                failures[run.key] = f"{type(err).__name__}: {err}"
            bar.update(1)
    elif todo:
        _run_on_ray(todo, results_dir, address, num_cpus, max_retries, threads, failures, bar)
    bar.close()
    if failures:
        raise RuntimeError(f"run_study: {len(failures)} of {len(runs)} runs failed (rerun to retry them): {failures}")
    return {r.key: read_result(results_dir, r) for r in runs}


def _run_on_ray(todo, results_dir, address, num_cpus, max_retries, threads, failures, bar) -> None:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("run_study(backend='ray') needs Ray: pip install 'postbc[ray]'") from err
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)  # fmt: skip
    try:
        task = ray.remote(num_cpus=1, max_retries=int(max_retries), retry_exceptions=False)(execute)
        refs = {task.remote(run.fn, dict(run.kwargs), threads): run for run in todo}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            run = refs.pop(done[0])
            key = run.key
            try:
                _write(results_dir, run, ray.get(done[0]))
            except Exception as err:  # noqa: BLE001 - a run that raised, or a worker lost more than max_retries times
                log.error("run_study: run %s failed: %s", key, err)
                failures[key] = f"{type(err).__name__}: {err}"
            bar.update(1)
    finally:
        if started:
            ray.shutdown()
