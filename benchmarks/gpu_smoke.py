"""GPU smoke run: the chain on an accelerator, tiny, with timings (run it by hand where CUDA exists).

On the contextual bandit (no simulator needed) and ``--device`` (default ``cuda``), in this order:

1. ``pretrain``: a small diffusion policy (DDIM-4, 128 x 2) for ``--pretrain-steps`` steps on synthetic
   chunk demos held in a CPU replay buffer (each batch moved to the device);
2. ``ensemble``: an 8-member posterior ensemble fitted on the device (``PosteriorEnsemble.fit(device=)``);
3. ``dsrl``: DSRL-SAC and DSRL-NA on the noise-action env (env on the CPU, actor, critics, replay buffer and
   DSRL-NA's frozen decoder on the device), a warm-up batch and one batch of updates each;
4. ``dppo``: one DPPO iteration (``finetune_dppo``'s ``Collector(policy_device=device, env_device="cpu")`` batch, GAE,
   one epoch).

Each stage prints its wall time and checks that the trained modules are on the device. Without CUDA (or with
``--device`` naming an absent one) it prints why and exits with status 0, so it can sit in any script.

Run::

    .venv/bin/python -m benchmarks.gpu_smoke                 # cuda
    .venv/bin/python -m benchmarks.gpu_smoke --device cuda:1 --pretrain-steps 500
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

import torch


def _available(device: torch.device) -> str | None:
    """Why ``device`` cannot run here, or None."""
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return "CUDA is not available on this machine (torch.cuda.is_available() is False)"
        if device.index is not None and device.index >= torch.cuda.device_count():
            return f"{device} is absent: this machine has {torch.cuda.device_count()} CUDA device(s)"
    elif device.type == "mps" and not torch.backends.mps.is_available():
        return "MPS is not available on this machine"
    return None


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(name: str, device: torch.device, fn):
    _sync(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    print(f"{name:<10s} {time.perf_counter() - t0:8.2f} s", flush=True)
    return out


def _on(module, device: torch.device, what: str) -> None:
    where = {p.device.type for p in module.parameters()}
    if where != {device.type}:
        raise AssertionError(f"{what}: parameters on {where}, expected {device.type}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--pretrain-steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    why = _available(device)
    if why is not None:
        print(f"gpu_smoke: skipped, {why}; nothing was run")
        return 0

    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs import TransformedEnv
    from torchrl.modules import MLP, ValueOperator

    from postbc.envs.bandit import ContextualBandit
    from postbc.losses import DiffusionLoss
    from postbc.losses.dppo import DPPOLoss
    from postbc.losses.dsrl import make_dsrl_na, make_dsrl_sac
    from postbc.modules import DiffusionPolicy
    from postbc.modules.dppo import DiffusionChainActor
    from postbc.posterior.ensemble import PosteriorEnsemble
    from postbc.train import FinetuneSchedule, pretrain
    from postbc.train.finetune_dppo import finetune_dppo
    from postbc.train.finetune_dsrl import finetune_dsrl
    from postbc.transforms import ExecuteChunk
    from postbc.transforms.noise_to_action import NoiseToAction

    torch.manual_seed(args.seed)
    print(f"gpu_smoke on {device} ({torch.cuda.get_device_name(device) if device.type == 'cuda' else device.type}), "
          f"torch {torch.__version__}")  # fmt: skip
    n, horizon = 2048, 2
    obs = torch.rand(n, 2) * 2 - 1
    demos = TensorDict(observation=obs, action=obs.unsqueeze(1).expand(n, horizon, 2).clone() * 0.5,
                       episode=torch.arange(n) // 8, batch_size=[n])  # fmt: skip
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=256,
                                    generator=torch.Generator().manual_seed(args.seed))  # fmt: skip
    buffer.extend(demos.exclude("episode"))
    policy = DiffusionPolicy(2, 2, horizon=horizon, width=128, num_blocks=2, num_inference_steps=4)
    loss = DiffusionLoss(policy)
    stats = _timed("pretrain", device, lambda: pretrain(loss, buffer, steps=args.pretrain_steps, progress=False,
                                                        device=device))  # fmt: skip
    _on(policy, device, "pretrain")
    print(f"           {stats['steps_per_s']:.0f} steps/s, final loss {stats['loss_diffusion']:.4f}")

    ens = PosteriorEnsemble(2, horizon * 2, num_members=8, hidden_sizes=(64, 64))
    _timed("ensemble", device, lambda: ens.fit(demos, horizon=horizon, steps=100, progress=False, device=device,
                                               band=None))  # fmt: skip
    _on(ens, device, "ensemble")

    def noise_env(seed: int, configs=None):
        env = TransformedEnv(ContextualBandit(max_steps=4, configs=configs, seed=seed), ExecuteChunk(horizon))
        return env.append_transform(NoiseToAction(policy.cpu()))  # its own frozen copy; the finetuner moves it

    for name, make in (("dsrl-sac", make_dsrl_sac), ("dsrl-na", make_dsrl_na)):
        env, eval_env = noise_env(args.seed), noise_env(args.seed + 1, range(100, 110))
        actor, *_, dsrl_loss = make(env, hidden=64, num_layers=2)
        schedule = FinetuneSchedule(total_steps=64, eval_episodes=2, eval_seed=12345, progress=False)
        run = functools.partial(finetune_dsrl, env, eval_env, actor, dsrl_loss, schedule, warmup_steps=32,
                                frames_per_batch=16, batch_size=64, device=device)  # fmt: skip
        out = _timed(name, device, run)
        _on(actor, device, name)
        print(f"           {out['updates']} updates, final success {out['final']['success_rate']:.2f}")

    chunk_env = TransformedEnv(ContextualBandit(seed=args.seed), ExecuteChunk(horizon, gamma=0.9))
    chain = DiffusionChainActor(policy.cpu(), finetune_steps=2).to(device)
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[64]), in_keys=["observation"]).to(device)
    out = _timed("dppo", device, lambda: finetune_dppo(
        chunk_env, DPPOLoss(chain, critic), FinetuneSchedule(total_steps=64 * horizon, eval_episodes=2, progress=False),
        frames_per_batch=64, num_epochs=1, minibatch_size=32, gamma=0.9, eval_env=ContextualBandit(seed=args.seed + 1),
        device=device))  # fmt: skip
    _on(chain.finetuned, device, "dppo")
    print(f"           {out['updates']} updates, final success {out['final']['success_rate']:.2f}")
    print("gpu_smoke: every stage ran on", device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
