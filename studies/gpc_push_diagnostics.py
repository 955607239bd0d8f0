"""Why GPC-RANK does not help on push-v3: the world model's chunk-reward error against its spread over candidates.

For each policy seed of the push execution study (BC, 5 demos, expert noise 0.3; ``studies/deployment.py``)
and its exploration world model (that study's cache), the policy runs open loop on ``--episodes`` held-out
episodes with the task's dense reward (what the model's reward head learned). At every chunk decision:

* the model's predicted reward of the executed ``h = 4`` actions against the env's (the sum of the 4 rewards),
  pooled over decisions: RMSE, Pearson and Spearman correlation, and the true value's std across decisions;
* the std, over N = 16 policy samples at that state, of the score GPC-RANK ranks by
  (:class:`~postbc.modules.WorldModelScore`), i.e. how far apart the candidates are in the model's eyes.

A ranking is informative only where the candidates' spread is large against the model's error. Writes
``studies/results/deployment/gpc_push_diagnostics.json``.

Run (one core, ~5 min)::

    .venv/bin/python -m studies.gpc_push_diagnostics --seeds 0 1 2 --episodes 10
"""

from __future__ import annotations

import argparse
import functools

import numpy as np
import torch
from tensordict import TensorDict

from postbc import keys, pipeline
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.modules import WorldModelScore
from postbc.pipeline import stream_seed
from studies.deployment import GPC_SAMPLES, OUT, RUNS, gpc_world_models
from studies.sample_efficiency import config, study_policy


def ranks(x: np.ndarray) -> np.ndarray:
    """0-based ranks of ``x`` (ties broken by order; the values here are continuous)."""
    return np.argsort(np.argsort(x)).astype(float)


def decision_stats(rollout, policy, model, score: WorldModelScore, h: int, action_dim: int) -> dict:
    """Per executed full chunk of one episode: (predicted reward, true reward, score std over N candidates)."""
    full = rollout.get((keys.NEXT, keys.EXECUTED_STEPS)).reshape(-1) == h  # (T,) the last chunk may be cut
    obs = rollout.get(keys.OBSERVATION)[full]  # (T', D)
    chunk = rollout.get(keys.ACTION)[full].reshape(-1, h, action_dim)  # (T', h, A) the executed actions
    true = rollout.get((keys.NEXT, keys.REWARD)).reshape(-1)[full]  # (T',) their summed dense reward
    predicted = model.rollout(obs, chunk)[1].sum(-1)  # (T',)
    candidates = policy.sample(TensorDict(observation=obs, batch_size=[obs.shape[0]]), GPC_SAMPLES)  # (N, T', H, A)
    pairs = obs.expand(GPC_SAMPLES, *obs.shape)  # (N, T', D): each candidate with its state, as BestOfNActor does
    spread = score.score(pairs, candidates[..., :h, :]).std(0)  # (T',)
    return {"predicted": predicted.tolist(), "true": true.tolist(), "spread": spread.tolist()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cfg = config("push-v3", ["demos.num=5", "demos.noise_std=0.3"])
    name, h = "push-v3_d5_n0.3", int(cfg.policy.action_steps)
    out = {"task": "push-v3", "cell": "d5_n0.3", "episodes": args.episodes, "num_samples": GPC_SAMPLES, "seeds": {}}
    for seed in args.seeds:
        demos, policy = study_policy(cfg, "bc", seed)
        policy.eval()
        explore_env = pipeline.make_base_env(cfg, "finetune", stream_seed("exploration", seed), reward=False)
        model = gpc_world_models(RUNS, f"_{name}", seed, policy, demos, explore_env, horizon=int(cfg.policy.horizon),
                                 action_steps=h)["explore"]  # fmt: skip
        eval_seed = stream_seed("eval", seed)
        env = pipeline.make_base_env(cfg, "eval", eval_seed, reward=False)  # the dense reward the model learned
        action_dim = int(env.action_spec.shape[-1])
        score = WorldModelScore(model, action_dim=action_dim, gamma=1.0, failure_cost=1.0)  # what GPC-RANK ranks by
        torch.manual_seed(eval_seed)
        with torch.no_grad():
            res = evaluate(policy, env, args.episodes, seed=eval_seed, action_steps=h, progress=False,
                           episode_info=functools.partial(decision_stats, policy=policy, model=model, score=score,
                                                          h=h, action_dim=action_dim))  # fmt: skip
        pooled = {k: np.concatenate([e[k] for e in res["episode_info"]]) for k in ("predicted", "true", "spread")}
        err = pooled["predicted"] - pooled["true"]
        out["seeds"][str(seed)] = {
            "decisions": int(err.size), "success_rate": res["success_rate"],
            "rmse": float(np.sqrt((err**2).mean())), "true_std": float(pooled["true"].std()),
            "pearson": float(np.corrcoef(pooled["predicted"], pooled["true"])[0, 1]),
            "spearman": float(np.corrcoef(ranks(pooled["predicted"]), ranks(pooled["true"]))[0, 1]),
            "candidate_score_std_median": float(np.median(pooled["spread"])),
            "candidate_score_std_mean": float(pooled["spread"].mean()),
        }  # fmt: skip
        print(seed, out["seeds"][str(seed)], flush=True)
    atomic_write_json(OUT / "gpc_push_diagnostics.json", out)


if __name__ == "__main__":
    main()
