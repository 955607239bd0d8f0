"""Stage 2, the posterior: a bootstrapped :class:`~postbc.posterior.PosteriorEnsemble` on the seed's demos and
every demo row annotated with its noise factor (PostBC's pretraining data), cached with its fit report.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import torch
from tensordict import TensorDict

from postbc import keys
from postbc.files import atomic_save, atomic_write_json
from postbc.pipeline.cache import StageCache
from postbc.pipeline.config_checks import run_device
from postbc.pipeline.demos import demo_inputs
from postbc.posterior import FIT_FORMAT_VERSION, PosteriorEnsemble


def ensemble_inputs(cfg, seed: int) -> dict:
    p, device = cfg.posterior, run_device(cfg)
    on = {} if device is None else {"device": str(device)}  # the CPU's keys stay those of runs before the key
    return {**on, "demos": demo_inputs(cfg, seed), "horizon": int(cfg.policy.horizon),
            "num_members": int(p.num_members), "hidden_sizes": list(p.hidden_sizes), "covariance": p.covariance,
            "bootstrap": p.bootstrap, "steps": int(p.steps), "batch_size": int(p.batch_size),
            "lr": float(p.lr), "stopping": p.stopping, "format": FIT_FORMAT_VERSION}  # fmt: skip


def ensemble_stage(cfg, seed: int, demos, normalizer, cache: StageCache):
    """Fit the bootstrapped ensemble on the demos and annotate every demo row with its noise factor."""
    p, horizon = cfg.posterior, int(cfg.policy.horizon)
    obs_dim, act_dim = demos[keys.OBSERVATION].shape[-1], demos[keys.ACTION].shape[-1]

    def build():
        device = run_device(cfg)  # on another device the ensemble moves its own copy of the shared normalizer
        ens = PosteriorEnsemble(
            obs_dim,
            horizon * act_dim,
            num_members=int(p.num_members),
            hidden_sizes=tuple(p.hidden_sizes),
            covariance=p.covariance,
            normalizer=normalizer if device is None else copy.deepcopy(normalizer),
        )
        ens.fit(demos, horizon=horizon, bootstrap=p.bootstrap, steps=int(p.steps), batch_size=int(p.batch_size),
                lr=float(p.lr), seed=seed, progress=bool(cfg.progress), stopping=p.stopping,
                device=device)  # fmt: skip
        return ens.annotate(demos, horizon), ens.fit_report

    def save(built, d: Path):
        annotated, report = built
        atomic_save(annotated.to_dict(), d / "annotated.pt")
        atomic_write_json(d / "fit_report.json", dataclasses.asdict(report))  # the calibration diagnostics

    def load(d: Path):  # the report stays on disk (ensemble_report reads it)
        annotated = TensorDict.from_dict(torch.load(d / "annotated.pt", weights_only=True), batch_size=demos.batch_size)
        return annotated, None

    (annotated, _), _ = cache.get("ensemble", ensemble_inputs(cfg, seed), build, save, load)
    return annotated


def ensemble_report(cfg, seed: int, cache: StageCache) -> dict | None:
    """The seed's ensemble fit report (:class:`~postbc.posterior.ensemble.FitReport`, a dict) if its stage kept one."""
    path = cache.dir("ensemble", ensemble_inputs(cfg, seed)) / "fit_report.json"
    return json.loads(path.read_text()) if path.exists() else None
