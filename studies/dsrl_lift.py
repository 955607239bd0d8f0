"""Does finetuning (DSRL, Best-of-N, DPPO) lift a weak BC policy on Meta-World? (by hand; one run per call).

The protocol (fixed before the reported seeds ran) is in ``docs/studies/dsrl_metaworld.md``, "DSRL finetuning
that finetunes": the BC policies of the sample-efficiency study's cells (push-v3 5 demos with expert
noise 0.3, pick-place-v3 5 demos with noise 0.1), rebuilt by the recipe's deterministic stages;
sparse ``success - 1`` reward; 150-step episodes; 40 evaluation episodes per point with fixed seeds;
the budget counts every env step (warm-up included); the diffusion weights stay frozen. Tuning seeds
(>= 100) evaluate on the "finetune" pool, reported seeds (0-2) on the held-out "eval" pool.

``run`` trains one (task, cell, seed) with ``recipes/metaworld_recipe.py``'s own finetuning stage and writes
``studies/results/dsrl_lift/<task>_<cell>_seed<k>[_<tag>].json`` (``best_of_n_lift/`` for
``--method best_of_n``, ``dppo_lift/`` for ``dppo``, ``filtered_bc_lift/`` for ``filtered_bc``,
``sac_scratch/`` for ``sac``, SAC from scratch): the curve with its training diagnostics and per-episode successes, wall
time, env steps and gradient steps per second. A killed run resumes from its checkpoint under
``runs/dsrl_lift/`` (``runs/best_of_n_lift/``). ``report`` tabulates every result file and plots the
curves; ``report --method best_of_n`` adds the seed-averaged, config-paired statistics of the
Best-of-N protocol. ``critic <run>`` measures a DSRL run's final critic against the returns in its
replay buffer.

Run (2 CPU cores: one run per core)::

    .venv/bin/python -m studies.dsrl_lift run --task push-v3 --demos 5 --noise 0.3 --seed 100 --split finetune
    .venv/bin/python -m studies.dsrl_lift run --task pick-place-v3 --demos 5 --noise 0.1 --seed 0
    .venv/bin/python -m studies.dsrl_lift report
    .venv/bin/python -m studies.dsrl_lift critic push-v3_d5_n0.3_seed100_D

Recipe overrides (``key=value``, e.g. ``finetune.dsrl.utd_ratio=0.5``) go after the options.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from postbc import pipeline
from postbc.files import atomic_write_json
from postbc.pipeline.finetuning import critics
from postbc.plots import markdown_table, plot_curve_panels
from postbc.train.checkpoint import load_checkpoint
from studies.sample_efficiency import config, study_policy

ROOT = Path(__file__).resolve().parent.parent

OUT = ROOT / "studies" / "results" / "dsrl_lift"
RUNS = ROOT / "runs" / "dsrl_lift"
BON_OUT = ROOT / "studies" / "results" / "best_of_n_lift"
BON_RUNS = ROOT / "runs" / "best_of_n_lift"
STEER_OUT = ROOT / "studies" / "results" / "steerability"
METHOD_DIRS = {"best_of_n": "best_of_n_lift", "dppo": "dppo_lift", "sac": "sac_scratch",
               "filtered_bc": "filtered_bc_lift"}  # the others: dsrl_lift
log = logging.getLogger("dsrl_lift")


def out_dirs(method: str) -> tuple[Path, Path]:
    """(results, run checkpoints) of a method."""
    if method in ("dsrl", "dsrl_na"):
        return OUT, RUNS
    name = METHOD_DIRS[method]
    return ROOT / "studies" / "results" / name, ROOT / "runs" / name


def result_path(task: str, cell: str, seed: int, tag: str, method: str = "dsrl") -> Path:
    """The result file of a run; a full env name's "/" becomes "_" (``robosuite/lift`` -> ``robosuite_lift_...``)."""
    return out_dirs(method)[0] / f"{task.replace('/', '_')}_{cell}_seed{seed}{'_' + tag if tag else ''}.json"


def settings(cfg, method: str) -> dict:
    """The finetuner's settings a result records (UTD, width, batch, ...)."""
    common = {"batch_size": int(cfg.replay_buffer.batch_size), "gamma_per_step": float(cfg.env.gamma),
              "action_steps": int(cfg.policy.action_steps)}  # fmt: skip
    if method == "best_of_n":
        b = cfg.finetune.best_of_n
        return {**common, "num_samples": int(b.num_samples), "expectile": float(b.expectile), "width": int(b.width),
                "utd_ratio": float(b.utd_ratio), "num_qvalue_nets": int(b.num_qvalue_nets),
                "aggregate": str(b.aggregate), "demo_fraction": float(b.demo_fraction),
                "base_rounds": int(b.base_rounds), "prefit_updates": int(b.prefit_updates),
                "frames_per_batch": int(cfg.finetune.frames_per_batch), "time_limit": str(b.time_limit)}  # fmt: skip
    if method == "dppo":
        p = cfg.finetune.dppo
        return {**common, "finetune_steps": int(p.finetune_steps), "num_epochs": int(p.num_epochs),
                "minibatch_size": int(p.minibatch_size), "critic_warmup_batches": int(p.critic_warmup_batches),
                "critic_width": int(p.critic_width), "frames_per_batch": int(cfg.finetune.frames_per_batch),
                "actor_lr": float(p.actor_lr), "critic_lr": float(p.critic_lr),
                "reward_scale": float(p.reward_scale)}  # fmt: skip
    if method == "filtered_bc":
        b = cfg.finetune.filtered_bc
        return {**common, "episodes_per_round": int(b.episodes_per_round),
                "updates_per_round": int(b.updates_per_round), "lr": float(b.lr),
                "exploration_std": float(b.exploration_std),
                "bc_batch_size": int(cfg.pretrain.batch_size)}  # fmt: skip
    d = cfg.finetune.dsrl
    return {**common, "utd_ratio": float(d.utd_ratio), "hidden": int(d.hidden), "num_layers": int(d.num_layers),
            "warmup_steps": int(d.warmup_steps), "alpha_init": float(d.alpha_init),
            "target_entropy": d.target_entropy, "normalize_obs": bool(d.normalize_obs),
            "time_limit": str(d.time_limit), "frames_per_batch": int(d.frames_per_batch),
            "alpha_lr": float(d.alpha_lr), "tau": float(d.tau), "distill_cache": bool(d.distill_cache),
            "unit_box": bool(d.unit_box), "other_actor_episodes": int(cfg.eval.other_actor_episodes)}  # fmt: skip


def run(args) -> dict:
    cell = f"d{args.demos}_n{args.noise}"
    path = result_path(args.task, cell, args.seed, args.tag, args.method)
    if path.exists():
        log.info("%s exists; nothing to do", path)
        return json.loads(path.read_text())
    overrides = [f"demos.num={args.demos}", f"demos.noise_std={args.noise}", f"finetune.method={args.method}",
                 f"finetune.env_steps={args.env_steps}", f"eval.episodes={args.episodes}",
                 f"eval.points={args.points}", f"eval.split={args.split}", *args.overrides]  # fmt: skip
    cfg = config(args.task, overrides)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    demos, policy = study_policy(cfg, "bc", args.seed)  # the study's cache: the same BC policies as its main runs
    build_s = time.perf_counter() - t0
    ckpt = out_dirs(args.method)[1] / path.stem / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    cfg.progress = bool(args.progress)
    out = pipeline.finetune_stage(cfg, policy, args.seed, ckpt, logger=None, demos=demos)
    result = {
        "task": args.task, "cell": cell, "seed": args.seed, "split": args.split, "tag": args.tag, "method": args.method,
        "overrides": list(args.overrides), "budget": args.env_steps, "episodes_per_point": args.episodes,
        "settings": settings(cfg, args.method),
        "curve": out["curve"], "env_steps": out["env_steps"], "grad_steps": out["updates"],
        "finetune_wall_s": out["total_wall_time_s"], "build_wall_s": build_s, "resumed_from": out["resumed_from"],
        "env_steps_per_s": out["env_steps_per_s"], "grad_steps_per_s": out["updates_per_s"],
    }  # fmt: skip
    if not out["stopped"]:
        atomic_write_json(path, result)
    return result


def run_results(out_dir: Path) -> list[tuple[Path, dict]]:
    """The (path, result) of every finetuning run in ``out_dir``, by name; summaries and the other studies'
    files there (e.g. ``pretrained_spread_*.json``) have no curve and are skipped."""
    found = ((p, json.loads(p.read_text())) for p in sorted(out_dir.glob("*.json")))
    return [(p, r) for p, r in found if "curve" in r]


def final_success(curve: list[dict]) -> float:
    """Mean success of the last two evaluation points (the issue's 'final')."""
    return float(np.mean([p["success_rate"] for p in curve[-2:]]))


def wall_minutes(result: dict) -> float:
    """A run's finetuning wall time across its resumes (the curve's cumulative clock where it has one)."""
    return float(result["curve"][-1].get("wall_time_s", result["finetune_wall_s"])) / 60


def paired_gain(first: dict, last: dict) -> np.ndarray:
    """Per-episode success differences ``last - first`` of two points evaluated on the same configs."""
    if first.get("config_ids") and first["config_ids"] != last["config_ids"]:
        raise ValueError("paired_gain: the two points were evaluated on different configs")
    return np.asarray(last["successes"], dtype=float) - np.asarray(first["successes"], dtype=float)


def t_interval(x: np.ndarray) -> tuple[float, float]:
    """95% t-interval of the mean of ``x``."""
    from scipy.stats import t

    half = t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size) if x.size > 1 else float("nan")
    return float(x.mean() - half), float(x.mean() + half)


def gain_target(runs: list[dict]) -> dict:
    """The protocol's gain target min(0.15, (pass@16 - pass@1) / 2), from the runs' policies' steerability files.

    pass@k: the share of 20 held-out configs solved by one of k rollouts of the pretrained policy with its own
    noise (``steerability.py --sampler normal --rollouts 16``), averaged over the seeds; {} until every seed
    has its file.
    """
    rates = {1: [], 16: []}
    for r in runs:
        path = STEER_OUT / f"{r['task']}_{r['cell']}_seed{r['seed']}_eval_normal.json"
        if not path.exists():
            return {}
        solved = json.loads(path.read_text()).get("solved_at")
        if not solved:
            return {}
        for k in rates:
            rates[k].append(float(solved[str(k)]))
    p1, p16 = float(np.mean(rates[1])), float(np.mean(rates[16]))
    return {"pass@1": p1, "pass@16": p16, "gain_target": min(0.15, (p16 - p1) / 2)}


def report_best_of_n() -> dict:
    """The Best-of-N protocol's statistics per task over the reported seeds (eval pool, untagged runs).

    Seed-averaged curve (120 episodes per point), the largest drop below the pretrained point, and the
    gain at the last point over the pretrained one, paired by episode (same eval seed, same configs),
    with a 95% t-interval over the pooled episode pairs.
    """
    runs: dict[str, list[dict]] = {}
    for _, r in run_results(BON_OUT):
        if r["split"] == "eval" and not r["tag"]:
            runs.setdefault(f"{r['task']} {r['cell']}", []).append(r)
    summary = {}
    for name, rs in runs.items():
        n = min(len(r["curve"]) for r in rs)
        curve = [float(np.mean([r["curve"][i]["success_rate"] for r in rs])) for i in range(n)]
        gain = np.concatenate([paired_gain(r["curve"][0], r["curve"][n - 1]) for r in rs])
        low, high = t_interval(gain)
        summary[name] = {"seeds": [r["seed"] for r in rs], "episodes_per_point": int(gain.size),
                         "env_steps": [int(np.mean([r["curve"][i]["env_steps"] for r in rs])) for i in range(n)],
                         "curve": curve, "max_drop": float(curve[0] - min(curve)), "gain": float(gain.mean()),
                         "gain_ci": (low, high), **gain_target(rs)}  # fmt: skip
        target = summary[name].get("gain_target")
        met = target is not None and gain.mean() >= target and low > 0 and summary[name]["max_drop"] <= 0.10
        verdict = "" if target is None else (
            f"; target gain {target:+.3f} (pass@16 {summary[name]['pass@16']:.3f}, "
            f"pass@1 {summary[name]['pass@1']:.3f}): {'met' if met else 'missed'}")
        print(f"{name}: seeds {summary[name]['seeds']}, curve " + " ".join(f"{c:.3f}" for c in curve)
              + f"; largest drop {summary[name]['max_drop']:.3f}; gain {gain.mean():+.3f} [{low:+.3f}, {high:+.3f}]"
              + verdict)
    if summary:
        atomic_write_json(BON_OUT / "summary.json", summary)
    return summary


def run_target(method: str, pretrained: float) -> float | None:
    """One run's target in the issue's protocol: DSRL (and filtered BC) max(0.80, pretrained + 0.30); DPPO
    pretrained - 0.05 (a seed-mean criterion, shown per run); none per run for Best-of-N (seed-averaged, see its
    summary) and SAC."""
    if method in ("dsrl", "filtered_bc"):  # filtered BC is held to DSRL's target
        return max(0.80, pretrained + 0.30)
    return pretrained - 0.05 if method == "dppo" else None


def report(args) -> None:
    out_dir = out_dirs(args.method)[0]
    rows, panels = [], {}
    for path, r in run_results(out_dir):
        pre, fin = r["curve"][0]["success_rate"], final_success(r["curve"])
        target = run_target(args.method, pre)
        rows.append({"run": path.stem, "split": r["split"], "pretrained": f"{pre:.2f}",
                     "final (last 2)": f"{fin:.2f}", "target": "-" if target is None else f"{target:.2f}",
                     "met": "-" if target is None else ("yes" if fin >= target else "no"),
                     "env steps": r["env_steps"], "grad steps": r["grad_steps"],
                     "wall min": f"{wall_minutes(r):.1f}",
                     "curve": " ".join(f"{p['success_rate']:.2f}" for p in r["curve"])})  # fmt: skip
        label = "tuning (finetune pool)" if r["split"] == "finetune" else "reported (eval pool)"
        tag = r["tag"] or ("v1" if args.method == "dppo" else "")  # DPPO's untagged runs are its first configuration
        panels.setdefault(f"{r['task']} {r['cell']}", {}).setdefault(f"{label}{' ' + tag if tag else ''}",
                                                                   []).append(r["curve"])  # fmt: skip
    table = markdown_table(rows, ["run", "split", "pretrained", "final (last 2)", "target", "met", "env steps",
                                  "grad steps", "wall min", "curve"])  # fmt: skip
    print(table)
    if panels:
        plot_curve_panels(panels, out_dir / "curves.png")
        print(f"plot: {out_dir / 'curves.png'}")
    if args.method == "best_of_n":
        report_best_of_n()
    if args.method == "dppo":
        report_dppo()


def report_dppo() -> dict:
    """DPPO's criterion per task and configuration (tag): seed-mean final >= seed-mean pretrained - 0.05.

    Reported (eval pool) runs only, grouped by tag (the untagged runs are the first configuration).
    """
    groups: dict[str, list[dict]] = {}
    for _, r in run_results(out_dirs("dppo")[0]):
        if r["split"] == "eval":
            groups.setdefault(f"{r['task']} {r['cell']} {r['tag'] or 'v1'}", []).append(r)
    summary = {}
    for name, rs in groups.items():
        pre = float(np.mean([r["curve"][0]["success_rate"] for r in rs]))
        fin = float(np.mean([final_success(r["curve"]) for r in rs]))
        summary[name] = {"seeds": [r["seed"] for r in rs], "pretrained": pre, "final": fin,
                         "target": pre - 0.05, "met": fin >= pre - 0.05}  # fmt: skip
        print(f"{name}: seeds {summary[name]['seeds']}, seed-mean pretrained {pre:.3f}, final {fin:.3f}, "
              f"target >= {pre - 0.05:.3f}: {'met' if fin >= pre - 0.05 else 'missed'}")
    if summary:
        atomic_write_json(out_dirs("dppo")[0] / "summary.json", summary)
    return summary


def mc_returns(reward: torch.Tensor, done: torch.Tensor, steps: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted return-to-go of each chunk transition in insertion order (an episode ends at ``done``).

    ``reward``, ``done``, ``steps`` ``[N]``; a chunk of ``k`` executed steps is discounted by ``gamma ** k``.
    A cut episode's tail counts 0: the return the TD target regresses onto when time-limit cuts are terminal.
    """
    out, acc = torch.zeros_like(reward), 0.0
    for i in range(reward.shape[0] - 1, -1, -1):
        acc = reward[i] + gamma ** float(steps[i]) * (0.0 if done[i] else acc)
        out[i] = acc
    return out


def run_state(path: Path) -> dict:
    """The algorithm's state in a run's checkpoint ("loss", "buffer", ...), in either checkpoint layout.

    Runs written before the shared finetuning driver kept it at the top level (Best-of-N's loss under "model").
    """
    ckpt = load_checkpoint(path)
    if "finetuner" in ckpt:
        return ckpt["finetuner"]
    return {**ckpt, "loss": ckpt["loss"] if "loss" in ckpt else ckpt["model"]}


def critic_best_of_n(run_name: str) -> dict:
    """How well a Best-of-N run's final critic ranks the executed candidates by their Monte Carlo returns.

    Every online transition of the run's buffer is a candidate chunk that was executed (a base-policy
    sample in the base round, Best-of-N's choice later); its return is the discounted return-to-go of
    its episode. Reports the ranking score (min over the heads) against those returns: means, Pearson,
    Spearman, each head's spread, and the same within the episodes that end in success (a failing
    episode's return is cut at the time limit, which the critic's target bootstraps through).
    Writes ``studies/results/best_of_n_lift/critic/<run>.json``.
    """
    from scipy.stats import spearmanr
    from tensordict import TensorDict
    from torchrl.objectives.utils import ValueEstimators

    from postbc.losses import best_of_n_loss
    from postbc.modules.best_of_n import LossQEnsemble

    res = json.loads((BON_OUT / f"{run_name}.json").read_text())
    st = res["settings"]
    state = run_state(BON_RUNS / run_name / "checkpoint.pt")
    storage = state["buffer"]["_storage"]
    n, data = int(storage["_len"]), dict(storage["_storage"])
    key = pipeline.TIMED_OBSERVATION if st.get("time_limit") == "terminal" else pipeline.NORMALIZED_OBSERVATION
    obs, chunk = data[key][:n], data["action"][:n]  # (N, D), (N, h*A)
    reward, done = data["next.reward"][:n].squeeze(-1), data["next.done"][:n].squeeze(-1)  # (N,)
    steps, terminated = data["next.executed_steps"][:n].squeeze(-1), data["next.terminated"][:n].squeeze(-1)
    G = mc_returns(reward, done, steps, float(st["gamma_per_step"]))
    success = torch.zeros(n, dtype=torch.bool)  # the transition belongs to an episode that ends in success
    flag = False
    for i in range(n - 1, -1, -1):
        flag = bool(terminated[i]) if done[i] else flag
        success[i] = flag
    q, v = critics(None, obs.shape[-1], chunk.shape[-1], int(st["width"]), observation_key=key)
    loss = best_of_n_loss(q, v, num_qvalue_nets=int(st["num_qvalue_nets"]), expectile=float(st["expectile"]),
                          critic_observation_key=key)  # fmt: skip
    loss.make_value_estimator(ValueEstimators.TD0, gamma=float(st["gamma_per_step"]))  # as the loop did
    loss.load_state_dict(state["loss"])
    td = TensorDict({key: obs, "action": chunk}, batch_size=[n])
    with torch.no_grad():
        heads = LossQEnsemble(loss).heads(td).squeeze(-1)  # (K, N)
    Q = heads.min(0).values
    out = {"run": run_name, "transitions": n, "episodes": int(done.sum()), "mean_q": float(Q.mean()),
           "mean_return": float(G.mean()), "pearson": float(np.corrcoef(Q.numpy(), G.numpy())[0, 1]),
           "spearman": float(spearmanr(Q, G).correlation),
           "spearman_per_head": [float(spearmanr(h, G).correlation) for h in heads],
           "mean_head_gap": float((heads.max(0).values - heads.min(0).values).mean()),
           "spearman_success_episodes": float(spearmanr(Q[success], G[success]).correlation),
           "spearman_failing_episodes": float(spearmanr(Q[~success], G[~success]).correlation),
           "q_success_episodes": float(Q[success].mean()), "return_success_episodes": float(G[success].mean()),
           "q_failing_episodes": float(Q[~success].mean()),
           "return_failing_episodes": float(G[~success].mean())}  # fmt: skip
    print(json.dumps(out, indent=1))
    atomic_write_json(BON_OUT / "critic" / f"{run_name}.json", out)
    return out


def snapshot(args) -> dict:
    """A stopped run's curve as read from its checkpoint, to ``results/dsrl_lift/tried/<run>_to<k>k.json`` (k: the
    last point's env steps, in thousands)."""
    st = load_checkpoint(args.checkpoint)["driver"]
    name = Path(args.checkpoint).parent.name
    last = st["curve"][-1]["env_steps"] if st["curve"] else 0
    out = OUT / "tried" / f"{name}_to{round(last / 1000)}k.json"
    res = {"run": name, "stopped": True, "note": args.note, "overrides": list(args.overrides), "curve": st["curve"],
           "env_steps": st["env_steps"], "grad_steps": st["updates"], "finetune_wall_s": st["wall_time_s"]}  # fmt: skip
    atomic_write_json(out, res)
    print(out)
    return res


def critic(args) -> dict:
    """How well the final critic of a run predicts the returns in its own replay buffer.

    Loads ``runs/dsrl_lift/<run>/checkpoint.pt`` (the last one of the run) and writes
    ``studies/results/dsrl_lift/critic/<run>.json``, over every
    stored chunk transition: mean ``min_j Q_j(s, w)`` against the mean return-to-go (scaled units), their
    Pearson and Spearman correlations, Q on transitions of successful vs failing episodes, and Q at
    ``w = 0`` / uniform ``w`` / the stored ``w`` (how much the critic's value depends on the noise).
    """
    from scipy.stats import spearmanr
    from torch.func import functional_call

    from postbc.modules.mlp import MLP

    if (BON_OUT / f"{args.run}.json").exists():
        return critic_best_of_n(args.run)
    res = json.loads((OUT / f"{args.run}.json").read_text())
    state = run_state(RUNS / args.run / "checkpoint.pt")
    storage = state["buffer"]["_storage"]
    n, data = int(storage["_len"]), dict(storage["_storage"])
    timed = res["settings"].get("time_limit") == "terminal"
    obs_key = "observation_timed" if timed else "observation_normalized"
    obs, noise = data[obs_key][:n], data["action"][:n]  # (N, obs_dim), (N, H*A)
    reward, done = data["next.reward"][:n].squeeze(-1), data["next.done"][:n].squeeze(-1)  # (N,)
    terminated, steps = data["next.terminated"][:n].squeeze(-1), data["next.executed_steps"][:n].squeeze(-1)
    G = mc_returns(reward, done, steps, float(res["settings"]["gamma_per_step"]))
    success = torch.zeros(n, dtype=torch.bool)  # the transition belongs to an episode that ends in success
    flag = False
    for i in range(n - 1, -1, -1):
        flag = bool(terminated[i]) if done[i] else flag
        success[i] = flag
    params = {k.removeprefix("qvalue_network_params.module."): v for k, v in state["loss"].items()
              if k.startswith("qvalue_network_params.")}  # fmt: skip
    net = MLP(obs.shape[-1] + noise.shape[-1], 1, hidden=int(res["settings"]["hidden"]),
              num_layers=int(res["settings"]["num_layers"]))  # fmt: skip

    def q(w: torch.Tensor) -> torch.Tensor:  # min over the critics, (N,)
        with torch.no_grad():
            return torch.stack([functional_call(net, {k: v[j] for k, v in params.items()}, (obs, w)).squeeze(-1)
                                for j in range(next(iter(params.values())).shape[0])]).min(0).values  # fmt: skip

    Q = q(noise)
    gen = torch.Generator().manual_seed(0)
    bound = float(noise.abs().max())
    out = {
        "run": args.run, "transitions": n, "episodes": int(done.sum()), "successes": int(terminated.sum()),
        "mean_q": float(Q.mean()), "mean_return": float(G.mean()),
        "pearson": float(np.corrcoef(Q.numpy(), G.numpy())[0, 1]), "spearman": float(spearmanr(Q, G).correlation),
        "q_success_episodes": float(Q[success].mean()), "return_success_episodes": float(G[success].mean()),
        "q_failing_episodes": float(Q[~success].mean()), "return_failing_episodes": float(G[~success].mean()),
        "q_at_zero_noise": float(q(torch.zeros_like(noise)).mean()),
        "q_at_uniform_noise": float(q((torch.rand(noise.shape, generator=gen) * 2 - 1) * bound).mean()),
        "q_at_stored_noise": float(Q.mean()),
    }  # fmt: skip
    print(json.dumps(out, indent=1))
    atomic_write_json(OUT / "critic" / f"{args.run}.json", out)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="phase", required=True)
    r = sub.add_parser("run")
    r.add_argument("--task", default="push-v3")
    r.add_argument("--demos", type=int, default=5)
    r.add_argument("--noise", type=float, default=0.3)
    r.add_argument("--seed", type=int, default=100)
    r.add_argument("--split", choices=("finetune", "eval"), default="finetune")
    r.add_argument("--env-steps", type=int, default=50_000)
    r.add_argument("--episodes", type=int, default=40)
    r.add_argument("--points", type=int, default=10)
    r.add_argument("--tag", default="")
    r.add_argument("--method", choices=("dsrl", "dsrl_na", "best_of_n", "dppo", "filtered_bc", "sac"), default="dsrl",
                   help="DSRL-SAC, DSRL-NA, Best-of-N (its protocol: --env-steps 20000 --points 4), DPPO, "
                        "success-filtered BC, or SAC from scratch (no demos, no policy)")
    r.add_argument("--progress", action="store_true")
    r.add_argument("overrides", nargs="*")
    rep = sub.add_parser("report")
    rep.add_argument("--method", choices=("dsrl", "best_of_n", "dppo", "filtered_bc", "sac"), default="dsrl",
                     help="which results to report (dsrl: DSRL-SAC and DSRL-NA)")
    c = sub.add_parser("critic")
    c.add_argument("run", help="a result name, e.g. push-v3_d5_n0.3_seed100_D (DSRL) or a best_of_n_lift one")
    snap = sub.add_parser("snapshot", help="a stopped run's curve from its checkpoint (tuning runs cut short)")
    snap.add_argument("checkpoint")
    snap.add_argument("--note", default="")
    snap.add_argument("overrides", nargs="*", help="the overrides the run was started with (recorded)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    {"run": run, "report": report, "critic": critic, "snapshot": snapshot}[args.phase](args)


if __name__ == "__main__":
    main()
