"""How much a noise-space finetuner could lift a frozen policy: its steerability ceiling (run by hand).

For each of ``--configs`` held-out configurations, roll the frozen pretrained policy out with the
diffusion noise of every chunk drawn uniformly in DSRL's box ``[-b, b]^(H x A)`` (the actions a
noise-space actor can choose), until one rollout succeeds or ``--rollouts`` have failed. The ceiling is
the share of configurations solved within ``--rollouts`` tries: an upper estimate of what a DSRL actor
could reach if it found the right noise (a state-dependent actor can do better than any open-loop
random draw only by chance combinations that 64 draws would also hit). A finetuner whose target is
above the ceiling misses it for lack of coverage, not for a defect of its own. The policy is the
one the DSRL lift benchmark finetunes (the sample-efficiency study's BC policy of that cell and seed,
from its cache).

Writes ``studies/results/steerability/<task>_<cell>_seed<k>_<split>.json``: per configuration the
index of the first successful rollout (None if none), the ceiling, and ``solved@k`` for k = 1 ... the
rollout budget (``solved@1`` is one uniform-noise rollout's success rate, per configuration). The
pretrained policy's own distribution (w ~ N(0, I)) is measured the same way with ``--noise normal``.

Run (one per core; a full env name's "/" becomes "_" in the file name)::

    .venv/bin/python -m studies.steerability --task push-v3 --demos 5 --noise 0.3 --seed 100 --split finetune
    .venv/bin/python -m studies.steerability --task robosuite/lift --demos 5 --noise 0.1 --seed 1 --split eval \
        env.max_episode_steps=200
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import RandomPolicy
from tqdm import tqdm

from postbc import keys, pipeline
from postbc.envs.configs import config_pool
from postbc.evaluate import close_keeping_threads, solved_within
from postbc.files import atomic_write_json
from postbc.train.dsrl_policies import GaussianNoisePolicy
from postbc.transforms.noise_to_action import NoiseToAction
from studies.sample_efficiency import config, study_policy

ROOT = Path(__file__).resolve().parent.parent

OUT = ROOT / "studies" / "results" / "steerability"
log = logging.getLogger("steerability")


def first_success(env, noise_policy, tries: int, max_decisions: int) -> int | None:
    """Index of the first successful rollout among ``tries`` of ``noise_policy`` (None: none)."""
    for i in range(tries):
        rollout = env.rollout(max_decisions, noise_policy, break_when_any_done=True)
        if bool(rollout.get((keys.NEXT, keys.SUCCESS)).any()):
            return i
    return None


def noise_policy(env, n2a: NoiseToAction, args):
    """Uniform in the box (the noise env's bounded action spec), or the pretrained policy's own w ~ N(0, I)."""
    if args.sampler == "uniform":
        return RandomPolicy(env.action_spec)
    return GaussianNoisePolicy(n2a.noise_dim, noise_bound=args.bound)


def batched_first_success(cfg, policy, ids: list[int], args) -> dict[str, int | None]:
    """The configurations side by side (:func:`postbc.evaluate.solved_within`), the policy's decoding batched over
    them, each configuration stopped at its first success."""
    n2a = NoiseToAction(policy, noise_bound=args.bound, action_steps=int(cfg.policy.action_steps))
    env = TransformedEnv(pipeline.configuration_envs(cfg, ids, 30_000 + args.seed), n2a)
    out = solved_within(noise_policy(env, n2a, args), env, args.rollouts, seed=30_000 + args.seed)
    close_keeping_threads(env)
    return {str(cid): f for cid, f in zip(ids, out["first_success"])}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--noise", type=float, default=0.3, help="the expert noise of the demos (the cell)")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--split", choices=("finetune", "eval"), default="finetune")
    parser.add_argument("--configs", type=int, default=20)
    parser.add_argument("--rollouts", type=int, default=64)
    parser.add_argument("--sampler", choices=("uniform", "normal"), default="uniform")
    parser.add_argument("--bound", type=float, default=1.5, help="DSRL's noise box")
    parser.add_argument("--engine", choices=("batched", "sequential"), default="batched",
                        help="batched: all configurations side by side (solved_within); sequential: one at a time")
    parser.add_argument("--out", type=Path, default=OUT, help="folder of the result file")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    cell = f"d{args.demos}_n{args.noise}"
    name = f"{args.task.replace('/', '_')}_{cell}_seed{args.seed}_{args.split}"
    path = args.out / f"{name}{'' if args.sampler == 'uniform' else '_normal'}.json"
    cfg = config(args.task, [f"demos.num={args.demos}", f"demos.noise_std={args.noise}", *args.overrides])
    _, policy = study_policy(cfg, "bc", args.seed)
    policy.eval()
    h = int(cfg.policy.action_steps)
    ids = config_pool(pipeline.task_name(cfg), args.split, args.configs)
    max_decisions = -(-int(cfg.env.max_episode_steps) // h)  # ceil: a cut chunk still counts as a decision
    res = json.loads(path.read_text()) if path.exists() else {
        "task": args.task, "cell": cell, "seed": args.seed, "split": args.split, "sampler": args.sampler,
        "bound": args.bound, "rollouts": args.rollouts, "action_steps": h, "first_success": {}}  # fmt: skip
    t0 = time.perf_counter()
    torch.manual_seed(30_000 + args.seed)
    todo = [cid for cid in ids if str(cid) not in res["first_success"]]  # the rest: resumed
    if args.engine == "batched" and todo:
        res["first_success"].update(batched_first_success(cfg, policy, todo, args))
        res["engine"] = "batched"
    for cid in tqdm(todo if args.engine == "sequential" else [], desc=f"{args.task} {cell} seed {args.seed}"):
        env = pipeline.make_chunk_env(cfg, [cid], 30_000 + args.seed)
        n2a = NoiseToAction(policy, noise_bound=args.bound, action_steps=h)
        env.append_transform(n2a)
        with torch.no_grad():
            res["first_success"][str(cid)] = first_success(env, noise_policy(env, n2a, args), args.rollouts,
                                                           max_decisions)  # fmt: skip
        log.info("config %d: first success at rollout %s", cid, res["first_success"][str(cid)])
        res["engine"] = "sequential"
        atomic_write_json(path, res)
    firsts = list(res["first_success"].values())
    res["ceiling"] = sum(f is not None for f in firsts) / len(firsts)
    res["solved_at"] = {k: sum(f is not None and f < k for f in firsts) / len(firsts) for k in (1, 2, 4, 8, 16, 32, 64)
                        if k <= args.rollouts}  # fmt: skip
    res["wall_s"] = res.get("wall_s", 0.0) + time.perf_counter() - t0  # this engine's, across resumes
    atomic_write_json(path, res)
    print(json.dumps({k: res[k] for k in ("task", "cell", "seed", "split", "sampler", "ceiling", "solved_at")}))


if __name__ == "__main__":
    main()
