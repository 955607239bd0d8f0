"""How a pretrained chunk policy is executed: open loop vs replanning, temporal ensembling and SGAC (run by hand).

The same frozen policy (the sample-efficiency study's BC policy of a cell and seed, from its cache) runs on
the held-out "eval" pool under each execution method, with and without Gaussian observation noise at
execution (:class:`~postbc.transforms.ObservationNoise`; sensor noise is where reactivity and smoothing
start to matter). Methods (:data:`METHODS`, fixed before the first run):

* ``open_loop``: the recipe's execution, the chunk's ``h = 4`` actions then a new chunk (vanilla);
* ``replan_1``: receding horizon, a new chunk every step, its first action executed;
* ``temporal_ensemble``: ACT's temporal ensembling (m = 0.01), a chunk every step;
* ``adaptive_chunking``: SGAC's adaptive chunking alone (w = 0): a candidate every step replaces the
  queue when its cosine similarity with the queued remainder is below 0.9;
* ``sgac``: self-guidance (w = 0.5, the observation of d = 1 step ago) + the same adaptive chunking;
* ``smoothing``: Gaussian smoothing (Block et al. 2023): a policy pretrained with observation noise of
  std 0.01 on every sample (``pretrain.obs_noise_std=0.01``, otherwise the same stages and seed),
  executed open loop (added after the first five, before any of its results);
* ``smoothing_pair``: the same smoothed policy executed with the same noise injected into every observation
  (:func:`~postbc.transforms.smoothing_pair`'s execution side), Block et al.'s pair; ``--smoothing-std`` sets
  the std of both (one float, or one per observation entry).

Every method sees the same configurations in the same order (``evaluate``'s seed) and the same noise
generator seed, per policy seed. Reported per (method, noise): held-out success over all seeds' episodes
with a Wilson 95% interval, the paired difference to ``open_loop`` (same seed and episode index) with a
95% t-interval, and the denoiser's forward passes per env step (a guided step counts 2).
Writes ``studies/results/deployment/<task>_<cell>.json`` (resumable per (method, noise, seed)) and
``deployment_<task>_<cell>.png``.

Run (one core, ~1 h at the defaults)::

    .venv/bin/python -m studies.deployment --task push-v3 --demos 5 --noise 0.3 --seeds 0 1 2 --episodes 50
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import InitTracker

from postbc import keys, pipeline
from postbc.evaluate import evaluate, wilson_interval
from postbc.files import atomic_save, atomic_write_json
from postbc.modules import (
    ChunkQueueActor,
    ChunkWorldModel,
    SelfGuidedChunkActor,
    TemporalEnsembleActor,
    WorldModelOptActor,
    WorldModelScore,
)
from postbc.modules.best_of_n import BestOfNActor
from postbc.modules.world_model import exploration_transitions, fit_world_model
from postbc.pipeline import stream_seed
from postbc.transforms import ObservationNoise, smoothing_pair
from studies.sample_efficiency import config, study_policy

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "studies" / "results" / "deployment"
METHODS = ("open_loop", "replan_1", "temporal_ensemble", "adaptive_chunking", "sgac", "smoothing", "smoothing_pair")
SMOOTHED = ("smoothing", "smoothing_pair")  # the methods that run the smoothed policy
GPC_METHODS = ("gpc_rank", "gpc_rank_noexplore", "gpc_opt")
GPC_SAMPLES, GPC_OPT_STEPS, GPC_OPT_LR = 16, 10, 0.05  # GPC-RANK's N, GPC-OPT's Adam steps and learning rate
EXPLORATION_EPISODES, EXPLORATION_NOISE, WM_STEPS = 100, 0.3, 5000  # GPC's world-model data and fit
RUNS = ROOT / "runs" / "deployment"
SMOOTHING_STD = 0.01  # the smoothing policy's training-time observation noise (env units)
OBS_NOISES = (0.0, 0.01)
log = logging.getLogger("deployment")


class CountingPolicy(TensorDictModuleBase):
    """Counts the chunks a policy samples (each costs ``passes`` denoiser forward passes)."""

    def __init__(self, policy, passes: int) -> None:
        super().__init__()
        self.policy, self.passes, self.calls = policy, int(passes), 0
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, tensordict):
        self.calls += self.passes * max(1, tensordict.batch_size.numel())
        return self.policy(tensordict)


class CountingSampler(CountingPolicy):
    """:class:`CountingPolicy` that also counts ``sample(td, N)`` (N chunks per row) and exposes ``horizon``."""

    @property
    def horizon(self) -> int:
        return self.policy.horizon

    def sample(self, tensordict, num_samples: int):
        self.calls += self.passes * num_samples * max(1, tensordict.batch_size.numel())
        return self.policy.sample(tensordict, num_samples)


class CountingModel:
    """A world model that counts its chunk rollouts (rows)."""

    def __init__(self, model) -> None:
        self.model, self.rows = model, 0

    def rollout(self, observation, actions):
        self.rows += max(1, observation.shape[:-1].numel())
        return self.model.rollout(observation, actions)


def gpc_world_models(directory: Path, tag: str, seed: int, policy, demos, explore_env, *, horizon: int,
                     action_steps: int) -> dict:  # fmt: skip
    """GPC's two world models of one policy seed: ``"explore"`` on the demos plus :data:`EXPLORATION_EPISODES`
    rollouts of the policy (``action_steps`` of every chunk) with Gaussian action noise :data:`EXPLORATION_NOISE`
    on ``explore_env``, and ``"demos"`` on the demos alone (the paper's ablation). Each
    :class:`~postbc.modules.ChunkWorldModel` (256 x 3) takes :data:`WM_STEPS` Adam steps; cached as
    ``<directory>/world_model_<name><tag>_seed<seed>.pt``.
    """
    keep = [keys.OBSERVATION, keys.ACTION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.REWARD),
            (keys.NEXT, keys.TERMINATED), (keys.NEXT, keys.SUCCESS)]  # fmt: skip
    data, models = {"demos": demos.select(*keep)}, {}
    obs_dim, action_dim = demos[keys.OBSERVATION].shape[-1], demos[keys.ACTION].shape[-1]
    for name in ("explore", "demos"):
        path = directory / f"world_model_{name}{tag}_seed{seed}.pt"
        model = ChunkWorldModel(obs_dim, action_dim, hidden=256, num_layers=3)
        if path.exists():
            model.load_state_dict(torch.load(path, weights_only=True))
        else:
            if name == "explore":
                actor = ChunkQueueActor(policy, n_steps=horizon, replan_interval=action_steps, action_keys=["action"])
                torch.manual_seed(stream_seed("exploration", seed))
                explore = exploration_transitions(explore_env, actor, EXPLORATION_EPISODES, noise_std=EXPLORATION_NOISE,
                                                  seed=stream_seed("exploration", seed))  # fmt: skip
                log.info("seed %d: %d exploration transitions, %d failures", seed, explore.shape[0],
                         int((explore["next", "terminated"] & ~explore["next", "success"]).sum()))  # fmt: skip
                data["explore"] = torch.cat([data["demos"], explore.select(*keep)], 0)
            torch.manual_seed(seed)
            stats = fit_world_model(model, data[name], steps=WM_STEPS, batch_size=256, lr=1e-3, seed=seed)
            log.info("seed %d world model %s: %s", seed, name, stats)
            atomic_save(model.state_dict(), path)
        models[name] = model.eval()
    return models


def make_gpc_actor(method: str, policy, models: dict, action_steps: int, *, action_dim: int, low=-1.0, high=1.0):
    """GPC (Qi et al. 2025) around ``policy``: ``gpc_rank*`` is N = :data:`GPC_SAMPLES` chunks ranked by
    :class:`~postbc.modules.WorldModelScore`, ``gpc_opt`` refines one sample by :data:`GPC_OPT_STEPS` Adam steps
    through the model, ``gpc_rank_opt`` both. The model is ``models["demos"]`` for ``gpc_rank_noexplore``,
    ``models["true"]`` for ``gpc_rank_true`` and ``models["explore"]`` otherwise (:func:`gpc_world_models`).
    Returns ``(actor, action_steps for evaluate, denoiser passes so far, world-model rollouts so far)``.
    """
    name = {"gpc_rank_noexplore": "demos", "gpc_rank_true": "true"}.get(method, "explore")
    counted = CountingSampler(policy, int(getattr(policy, "num_inference_steps", getattr(policy, "num_steps", 1))))
    counting = CountingModel(models[name])
    score = WorldModelScore(counting, action_dim=action_dim, gamma=1.0, failure_cost=1.0)
    proposal = counted
    if method.startswith("gpc_rank"):
        proposal = BestOfNActor(counted, score, num_samples=GPC_SAMPLES, action_steps=action_steps).chunk_policy()
    if method.endswith("opt"):
        proposal = WorldModelOptActor(proposal, score, steps=GPC_OPT_STEPS, lr=GPC_OPT_LR, action_steps=action_steps,
                                      low=low, high=high)  # fmt: skip
    return proposal, action_steps, lambda: counted.calls, lambda: counting.rows


def make_actor(method: str, policy, horizon: int, action_steps: int):
    """``(actor, action_steps for evaluate, a function giving the denoiser passes so far)``."""
    passes = int(getattr(policy, "num_inference_steps", getattr(policy, "num_steps", 1)))
    if method in ("open_loop", *SMOOTHED):  # smoothing: the smoothed policy, executed as the baseline
        counted = CountingPolicy(policy, passes)
        return counted, action_steps, lambda: counted.calls
    if method == "replan_1":
        counted = CountingPolicy(policy, passes)
        return ChunkQueueActor(counted, n_steps=horizon, replan_interval=1, action_keys=["action"]), None, \
            lambda: counted.calls  # fmt: skip
    if method == "temporal_ensemble":
        counted = CountingPolicy(policy, passes)
        return TemporalEnsembleActor(counted, horizon=horizon, m=0.01), None, lambda: counted.calls
    guidance = 0.5 if method == "sgac" else 0.0
    actor = SelfGuidedChunkActor(policy, guidance=guidance, delay=1, threshold=0.9, sample_every=1)
    return actor, None, lambda: actor.network_calls


def max_coverage(rollout) -> float | None:
    """Push-T's metric, the episode's largest ``("next", "coverage")`` (at decision ends); None on other tasks."""
    nxt = rollout.get(keys.NEXT)
    return float(nxt.get("coverage").max()) if "coverage" in nxt.keys() else None


def run_cell(cfg, policy, method: str, obs_noise: float, seed: int, episodes: int, models: dict | None = None,
             smoothing_std=SMOOTHING_STD) -> dict:  # fmt: skip
    eval_seed = stream_seed("eval", seed)
    env = pipeline.make_base_env(cfg, "eval", eval_seed)
    env.append_transform(ObservationNoise(obs_noise, seed=eval_seed))
    if method == "smoothing_pair":  # the pair's execution side: the training std on every observation too
        env.append_transform(smoothing_pair(smoothing_std, seed=stream_seed("obs_noise", seed))[1])
    env.append_transform(InitTracker())
    rollouts = lambda: 0  # noqa: E731
    if method in GPC_METHODS:
        actor, steps, calls, rollouts = make_gpc_actor(method, policy, models, int(cfg.policy.action_steps),
                                                       action_dim=int(env.action_spec.shape[-1]))  # fmt: skip
    else:
        actor, steps, calls = make_actor(method, policy, int(cfg.policy.horizon), int(cfg.policy.action_steps))
    torch.manual_seed(eval_seed)
    t0 = time.perf_counter()
    res = evaluate(actor, env, episodes, seed=eval_seed, action_steps=steps, progress=False, episode_info=max_coverage)
    env_steps = sum(res["lengths"])
    coverage = {"max_coverage": res["episode_info"]} if res["episode_info"][0] is not None else {}
    return {"successes": res["successes"], "success_rate": res["success_rate"], "env_steps": env_steps, **coverage,
            "network_passes_per_step": calls() / max(1, env_steps),
            "world_model_rollouts_per_step": rollouts() / max(1, env_steps),
            "wall_s": time.perf_counter() - t0}  # fmt: skip


def paired_t(diffs: list[float]) -> tuple[float, float, float]:
    """Mean and 95% t-interval of paired differences."""
    x = np.asarray(diffs, dtype=float)
    mean = float(x.mean())
    half = 1.96 * float(x.std(ddof=1)) / math.sqrt(len(x)) if len(x) > 1 else float("nan")
    return mean, mean - half, mean + half


def summarize(res: dict) -> list[dict]:
    rows = []
    for noise in res["obs_noises"]:
        base = res["runs"].get(f"open_loop/{noise}", {})
        for method in res["methods"]:
            runs = res["runs"].get(f"{method}/{noise}", {})
            seeds = sorted(set(runs) & set(base))
            if not seeds:
                continue
            succ = [s for k in seeds for s in runs[k]["successes"]]
            diffs = [float(a) - float(b) for k in seeds for a, b in zip(runs[k]["successes"], base[k]["successes"])]
            per_episode = float(np.mean([runs[k]["wall_s"] / len(runs[k]["successes"]) for k in seeds]))
            mean, lo, hi = paired_t(diffs)
            ci = wilson_interval(sum(succ), len(succ))
            coverage = {}
            if all("max_coverage" in runs[k] and "max_coverage" in base[k] for k in seeds):  # Push-T
                cov = [c for k in seeds for c in runs[k]["max_coverage"]]
                pairs = [(a, b) for k in seeds for a, b in zip(runs[k]["max_coverage"], base[k]["max_coverage"])]
                c_mean, c_lo, c_hi = paired_t([a - b for a, b in pairs])
                _, cov_lo, cov_hi = paired_t(cov)  # the mean's 95% t-interval
                coverage = {"max_coverage": float(np.mean(cov)), "coverage_ci": [cov_lo, cov_hi],
                            "coverage_diff_vs_open_loop": c_mean, "coverage_diff_ci": [c_lo, c_hi]}  # fmt: skip
            rows.append({"obs_noise": noise, "method": method, "seeds": len(seeds), "episodes": len(succ),
                         "success": sum(succ) / len(succ), "ci": [ci[0], ci[1]], "diff_vs_open_loop": mean,
                         "diff_ci": [lo, hi],
                         "passes_per_step": float(np.mean([runs[k]["network_passes_per_step"] for k in seeds])),
                         "world_model_rollouts_per_step": float(np.mean(
                             [runs[k].get("world_model_rollouts_per_step", 0.0) for k in seeds])),
                         "wall_s_per_episode": per_episode, **coverage})  # fmt: skip
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    noises = sorted({r["obs_noise"] for r in rows})
    if not noises:  # nothing to compare yet (no open_loop runs in this file)
        return
    fig, axes = plt.subplots(1, len(noises), figsize=(5 * len(noises), 3.6), squeeze=False)
    for ax, noise in zip(axes[0], noises):
        sel = [r for r in rows if r["obs_noise"] == noise]
        x = np.arange(len(sel))
        metric, ci, label = ("success", "ci", "held-out success [Wilson 95%]")
        if all("max_coverage" in r for r in sel):  # Push-T: its coverage metric
            metric, ci, label = ("max_coverage", "coverage_ci", "mean max coverage [95% t]")
        y = np.array([r[metric] for r in sel])
        err = np.array([[r[metric] - r[ci][0], r[ci][1] - r[metric]] for r in sel]).T.clip(min=0)  # (2, M)
        ax.bar(x, y, yerr=err, capsize=3, color=["0.6"] + ["C0"] * (len(sel) - 1))
        ax.set_xticks(x, [r["method"].replace("_", "\n") for r in sel], fontsize=8)
        ax.set_ylim(0, 1)
        ax.set_title(f"observation noise std {noise}")
        ax.set_ylabel(label)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--noise", type=float, default=0.3, help="the demos' expert noise (the cell)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=[*METHODS, *GPC_METHODS])
    parser.add_argument("--obs-noises", type=float, nargs="+", default=list(OBS_NOISES))
    parser.add_argument("--smoothing-std", type=float, nargs="+", default=[SMOOTHING_STD],
                        help="the smoothing methods' observation-noise std (one, or one per entry)")  # fmt: skip
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    cell = f"d{args.demos}_n{args.noise}"
    name = f"{args.task.replace('/', '_')}_{cell}"
    path = OUT / f"{name}.json"
    res = json.loads(path.read_text()) if path.exists() else {
        "task": args.task, "cell": cell, "episodes": args.episodes, "methods": list(args.methods),
        "obs_noises": list(args.obs_noises), "runs": {}}  # fmt: skip
    res["methods"] = list(dict.fromkeys([*res["methods"], *args.methods]))
    cfg = config(args.task, [f"demos.num={args.demos}", f"demos.noise_std={args.noise}", *args.overrides])
    smoothing_std = args.smoothing_std[0] if len(args.smoothing_std) == 1 else tuple(args.smoothing_std)
    std_override = smoothing_std if len(args.smoothing_std) == 1 else "[" + ",".join(map(str, smoothing_std)) + "]"
    if set(args.methods) & set(SMOOTHED):
        res.setdefault("smoothing_std", {}).update({m: list(args.smoothing_std) for m in args.methods if m in SMOOTHED})
    smoothed_cfg = config(args.task, [f"demos.num={args.demos}", f"demos.noise_std={args.noise}", *args.overrides,
                                      f"pretrain.obs_noise_std={std_override}"])  # fmt: skip
    for seed in args.seeds:
        demos, plain = study_policy(cfg, "bc", seed)
        smoothed = study_policy(smoothed_cfg, "bc", seed)[1] if set(args.methods) & set(SMOOTHED) else None
        models = None
        if set(args.methods) & set(GPC_METHODS):  # the dense task reward: the world model's reward head learns it
            explore_env = pipeline.make_base_env(cfg, "finetune", stream_seed("exploration", seed), reward=False)
            RUNS.mkdir(parents=True, exist_ok=True)
            models = gpc_world_models(RUNS, f"_{name}", seed, plain.eval(), demos, explore_env,
                                      horizon=int(cfg.policy.horizon),
                                      action_steps=int(cfg.policy.action_steps))  # fmt: skip
        for noise in args.obs_noises:
            for method in args.methods:
                policy = (smoothed if method in SMOOTHED else plain).eval()
                runs = res["runs"].setdefault(f"{method}/{noise}", {})
                if str(seed) in runs:
                    continue  # resumed
                with torch.no_grad():
                    runs[str(seed)] = run_cell(cfg, policy, method, noise, seed, args.episodes, models,
                                               smoothing_std=smoothing_std)  # fmt: skip
                log.info("seed %d noise %s %s: %.3f (%.1f passes / step, %.0f s)", seed, noise, method,
                         runs[str(seed)]["success_rate"], runs[str(seed)]["network_passes_per_step"],
                         runs[str(seed)]["wall_s"])  # fmt: skip
                atomic_write_json(path, res)
    res["summary"] = summarize(res)
    atomic_write_json(path, res)
    plot(res["summary"], OUT / f"deployment_{name}.png")
    for r in res["summary"]:
        print(f"{r['obs_noise']:>5} {r['method']:<18} {r['success']:.3f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}] "
              f"diff {r['diff_vs_open_loop']:+.3f} [{r['diff_ci'][0]:+.2f}, {r['diff_ci'][1]:+.2f}] "
              f"{r['passes_per_step']:.1f} passes/step")  # fmt: skip


if __name__ == "__main__":
    main()
