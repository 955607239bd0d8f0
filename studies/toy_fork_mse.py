"""toy/fork: an MSE regressor averages the two routes into the obstacle; the expert does not.

Collects expert demos on toy/fork ("demo" configs), fits a deterministic MSE-BC policy (MLP 3x256,
single-step actions H=1, normalized obs/actions through ``postbc.data.normalizer.Normalizer``), then
evaluates expert and MSE-BC on held-out "eval" configurations: success, collision, timeout, route
split (left share of all episodes, by ``postbc.envs.fork.route_of``) and the open-loop action
histogram at the fork state F (left a_x < -0.5 / average |a_x| <= 0.5 / right a_x > 0.5).

Run (about 1 minute on 2 CPU cores)::

    RL_LOGGING_LEVEL=WARNING .venv/bin/python -m studies.toy_fork_mse

Writes studies/results/toy_fork_mse.json and toy_fork_mse.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from postbc import keys
from postbc.data.normalizer import Normalizer
from postbc.envs import config_pool, make_env, make_expert
from postbc.envs.fork import FORK_STATE, fork_action_histogram, route_of

RESULTS = Path(__file__).parent / "results"


def collect(env, policy, num_episodes: int) -> TensorDict:
    """Flat transitions (observation, action) of ``num_episodes`` rollouts, episode index per row."""
    eps = []
    for e in range(num_episodes):
        td = env.rollout(1000, policy)
        td.set(keys.EPISODE, torch.full(td.shape, e, dtype=torch.int64))
        eps.append(td)
    return torch.cat(eps)  # (N,)


class MSEPolicy(nn.Module):
    """obs -> normalized action regressor; forward returns env-unit actions clipped to the box."""

    def __init__(self, norm: Normalizer, width: int = 256, depth: int = 3):
        super().__init__()
        layers, d = [], norm.obs_dim
        for _ in range(depth):
            layers += [nn.Linear(d, width), nn.ReLU()]
            d = width
        self.net = nn.Sequential(*layers, nn.Linear(d, norm.action_dim))
        self.norm = norm

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.norm.clip_action(self.norm.denormalize_action(self.net(self.norm.normalize_obs(obs))))


def evaluate(env, policy, num_episodes: int) -> dict:
    succ = coll = 0
    routes, lengths = [], []
    for _ in range(num_episodes):
        td = env.rollout(1000, policy)
        s = bool(td["next", keys.SUCCESS].any())
        c = bool(td["next", "collision"].any())
        succ += s
        coll += c
        lengths.append(td.shape[0])
        routes.append(route_of(td["next", keys.OBSERVATION]))
    n = num_episodes
    return {
        "episodes": n,
        "success": succ / n,
        "collision": coll / n,
        "timeout": (n - succ - coll) / n,
        "left_share": sum(r == -1 for r in routes) / n,
        "right_share": sum(r == 1 for r in routes) / n,
        "no_route_share": sum(r == 0 for r in routes) / n,
        "mean_length": sum(lengths) / n,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--out", default=str(RESULTS / "toy_fork_mse.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    name = "toy/fork"
    fork = torch.tensor([FORK_STATE])  # (1, 2)
    results = {"env": name, "demos": args.demos, "train_steps": args.steps, "horizon": 1, "runs": []}
    expert_hist = None
    for seed in args.seeds:
        torch.manual_seed(seed)
        t0 = time.time()
        env = make_env(name, seed=seed, configs=config_pool(name, "demo", args.demos))
        demos = collect(env, make_expert(name, seed=seed), args.demos)
        expert_at_fork = demos[keys.ACTION][(demos[keys.OBSERVATION] - fork).norm(dim=-1) < 1e-6]
        expert_hist = fork_action_histogram(expert_at_fork)
        norm = Normalizer.fit(demos, action_spec=env.action_spec)
        model = MSEPolicy(norm)
        opt = torch.optim.Adam(model.net.parameters(), lr=1e-3)
        obs_n = norm.normalize_obs(demos[keys.OBSERVATION])
        act_n = norm.normalize_action(demos[keys.ACTION])
        gen = torch.Generator().manual_seed(seed)
        for _ in range(args.steps):
            idx = torch.randint(0, len(obs_n), (256,), generator=gen)
            loss = (model.net(obs_n[idx]) - act_n[idx]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        policy = TensorDictModule(model, in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])
        eval_env = make_env(name, seed=seed, configs=config_pool(name, "eval", args.eval_episodes))
        with torch.no_grad():
            mse_fork_action = model(fork)[0]
            # the fork state and a ring of nearby states (radius 0.02) as in a noisy arrival
            ang = torch.linspace(0, 2 * torch.pi, 65)[:-1]
            ring = fork + 0.02 * torch.stack([ang.cos(), ang.sin()], -1)  # (64, 2)
            near = torch.cat([fork, ring])  # (65, 2)
            mse_hist = fork_action_histogram(model(near))
            mse_eval = evaluate(eval_env, policy, args.eval_episodes)
        expert_eval = evaluate(eval_env, make_expert(name, seed=1000 + seed), args.eval_episodes)
        run = {
            "seed": seed,
            "demo_transitions": len(demos),
            "expert_fork_samples": len(expert_at_fork),
            "final_train_loss": float(loss.detach()),
            "expert": expert_eval,
            "mse_bc": mse_eval,
            "expert_fork_histogram": expert_hist,
            "mse_fork_action": [round(float(v), 4) for v in mse_fork_action],
            "mse_fork_histogram_near_fork": mse_hist,
            "wall_s": round(time.time() - t0, 1),
        }
        results["runs"].append(run)
        print(json.dumps(run))
    results["summary"] = summarize(results["runs"])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    plot(results, Path(args.out).with_suffix(".png"))


def summarize(runs: list[dict]) -> dict:
    """Means over seeds; ``single_route_seeds`` counts seeds whose MSE-BC successes all took one route."""

    def mean(f):
        return round(sum(f(r) for r in runs) / len(runs), 4)

    out = {}
    for who in ("expert", "mse_bc"):
        for k in ("success", "collision", "timeout", "left_share", "right_share"):
            out[f"{who}_{k}"] = mean(lambda r, who=who, k=k: r[who][k])
    for c in ("left", "average", "right"):
        out[f"expert_fork_{c}"] = mean(lambda r, c=c: r["expert_fork_histogram"][c])
        out[f"mse_fork_{c}"] = mean(lambda r, c=c: r["mse_fork_histogram_near_fork"][c])
    out["mse_single_route_seeds"] = sum(min(r["mse_bc"]["left_share"], r["mse_bc"]["right_share"]) == 0 for r in runs)
    out["seeds"] = len(runs)
    return out


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = ["left", "average", "right"]
    exp = [sum(r["expert_fork_histogram"][c] for r in results["runs"]) / len(results["runs"]) for c in cats]
    mse = [sum(r["mse_fork_histogram_near_fork"][c] for r in results["runs"]) / len(results["runs"]) for c in cats]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    x = torch.arange(3).numpy()
    ax.bar(x - 0.2, exp, 0.4, label="expert (demos at F)")
    ax.bar(x + 0.2, mse, 0.4, label="MSE-BC (F and ring r=0.02)")
    ax.set_xticks(x, ["left a_x<-0.5", "average |a_x|<=0.5", "right a_x>0.5"])
    ax.set_ylabel("share of fork actions")
    ax.set_title("toy/fork: actions at the fork")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
