"""Scale-out on a local 2-worker Ray (one CPU each): the study grid, a killed worker, distributed collection.

One Ray instance serves the module (it starts in ~5 s; its workers are reused across tests). The
torch.distributed checks (DDP pretraining, the sharded ensemble) run under torchrun in
``tests/test_torchrun.py``.
"""

from __future__ import annotations

import json
import math
import os
import signal

import pytest
import torch

ray = pytest.importorskip("ray")

from postbc.distributed import Run, run_study  # noqa: E402
from postbc.examples import bandit_run  # noqa: E402

SMALL = {"demos": 16, "members": 4, "ensemble_steps": 30, "pretrain_steps": 30, "eval_episodes": 6}


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def grid(**kwargs) -> list[Run]:
    cells = [(s, m) for s in (0, 1) for m in ("bc", "postbc")]
    return [Run(f"{m}/seed{s}", bandit_run, {"seed": s, "method": m, **kwargs}) for s, m in cells]


@pytest.mark.learning
def test_study_on_ray_gives_the_in_process_numbers(local_ray, tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:  # the Ray study runs (and its workers start) while this process runs its own
        on_ray = pool.submit(run_study, grid(**SMALL), tmp_path / "ray", backend="ray", progress=False)
        local = run_study(grid(**SMALL), tmp_path / "local", progress=False)
        remote = on_ray.result(timeout=300)
    assert sorted(local) == sorted(remote) == ["bc/seed0", "bc/seed1", "postbc/seed0", "postbc/seed1"]
    assert {r["pid"] for r in remote.values()}.isdisjoint({os.getpid()}), "the Ray runs ran in this process"
    for key in local:  # same seeds, same code, one thread each: the same numbers to the bit
        for field in ("success_rate", "loss", "cov_trace"):
            assert local[key][field] == remote[key][field], (key, field, local[key][field], remote[key][field])
    # the grid is not degenerate: seeds differ, and PostBC's noise changes the pretraining loss
    assert local["bc/seed0"]["cov_trace"] != local["bc/seed1"]["cov_trace"]
    assert local["bc/seed0"]["loss"] != local["postbc/seed0"]["loss"]


def flaky_run(seed: int, marker: str, log: str) -> dict:
    """Kills its own worker (SIGKILL, as a lost node would) on its first attempt at seed 1; logs each completion."""
    if seed == 1 and not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    out = {"seed": seed, "square": seed * seed}
    with open(log, "a") as f:
        f.write(f"{seed}\n")
    return out


@pytest.mark.learning
def test_a_killed_worker_loses_no_run_and_runs_none_twice(local_ray, tmp_path):
    marker, log = tmp_path / "killed_pid", tmp_path / "completions"
    runs = [Run(f"seed{s}", flaky_run, {"seed": s, "marker": str(marker), "log": str(log)}) for s in range(4)]
    out = run_study(runs, tmp_path / "results", backend="ray", progress=False)
    assert marker.exists(), "the worker was never killed: the test tests nothing"
    assert out["seed1"]["pid"] != int(marker.read_text()), "seed 1's result came from the killed worker"
    assert [out[f"seed{s}"]["square"] for s in range(4)] == [0, 1, 4, 9]
    assert sorted(log.read_text().split()) == ["0", "1", "2", "3"], "a run was lost or completed twice"
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == [f"seed{s}.json" for s in range(4)]
    # a second call (a restarted driver) runs nothing: every result is on disk
    again = run_study(runs, tmp_path / "results", backend="ray", progress=False)
    assert again == out and sorted(log.read_text().split()) == ["0", "1", "2", "3"]


def failing_run(seed: int) -> dict:
    if seed == 2:
        raise ValueError("seed 2 diverged")
    return {"seed": seed}


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_run_that_raises_is_reported_and_the_others_are_kept(local_ray, tmp_path, backend):
    runs = [Run(f"seed{s}", failing_run, {"seed": s}) for s in range(4)]
    with pytest.raises(RuntimeError, match=r"1 of 4 runs failed.*seed2.*seed 2 diverged"):
        run_study(runs, tmp_path, backend=backend, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seed0.json", "seed1.json", "seed3.json"]
    assert json.loads((tmp_path / "seed3.json").read_text())["seed"] == 3


def test_bad_grids_are_refused(tmp_path):
    with pytest.raises(ValueError, match="key '../x'"):
        Run("../x", failing_run)
    with pytest.raises(ValueError, match="appears twice"):
        run_study([Run("a", failing_run, {"seed": 0})] * 2, tmp_path, progress=False)
    with pytest.raises(ValueError, match="backend must be one of"):
        run_study([], tmp_path, backend="slurm", progress=False)


def bandit_noise_env(policy, configs=None, seed=0):
    from torchrl.envs import TransformedEnv

    from postbc.envs.bandit import ContextualBandit
    from postbc.transforms import ExecuteChunk
    from postbc.transforms.noise_to_action import NoiseToAction

    env = TransformedEnv(ContextualBandit(max_steps=4, configs=configs, seed=seed), ExecuteChunk(2))
    return env.append_transform(NoiseToAction(policy))


@pytest.mark.learning
def test_dsrl_collects_on_two_ray_collectors_that_play_the_weights_they_are_sent(local_ray, monkeypatch):
    """DSRL's own cycle (collect, train, send the weights) on 2 remote collectors, one RayCollector for all checks."""
    import functools
    from datetime import timedelta

    import torchrl.weight_update._ray as ray_sync

    # TorchRL's weight-sync rendezvous waits 60 s for the remote collectors to join; on a loaded 2-core machine their
    # start took longer (measured: the test timed out twice at load ~4-7, and passed alone at load ~3)
    monkeypatch.setattr(ray_sync, "_DIST_TIMEOUT", timedelta(seconds=300))

    from postbc.losses.dsrl import make_dsrl_sac
    from postbc.modules.diffusion import DiffusionPolicy
    from postbc.train import FinetuneSchedule
    from postbc.train.finetune_dsrl import DSRLFinetuner, finetune_dsrl

    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    env_fn = functools.partial(bandit_noise_env, policy)
    actor, _, loss = make_dsrl_sac(env_fn(), hidden=16, num_layers=1)
    finetuner = DSRLFinetuner(env_fn, actor, loss, warmup_steps=16, batch_size=8, frames_per_batch=8,
                              collector_backend="ray", num_collectors=2)  # fmt: skip
    env_steps = 0

    def collect():
        nonlocal env_steps
        batch = finetuner.collect()
        env_steps += int(batch.get(("next", "executed_steps")).sum())
        return batch

    try:
        finetuner.start(0)
        warm = collect()  # the warm-up policy, w ~ N(0, I) clipped, drawn in each worker from its own seed
        assert warm.shape == (16,), warm.shape  # 2 collectors x 8 decisions
        assert torch.unique(warm["action"], dim=0).shape[0] == 16, "two rows drew the same noise"
        assert finetuner.train(warm, env_steps)["updates"] > 0  # the warm-up is over: updates, then the weights go out
        # a known actor: loc = c and the smallest scale (0.01) in every state, so w ~ 1.5 tanh(c) +- 0.02
        last = actor.module[0].module[0].net[-1]

        def set_loc(c: float) -> None:
            with torch.no_grad():
                last.weight.zero_()
                last.bias.copy_(torch.cat([torch.full((4,), c), torch.full((4,), -30.0)]))

        def mean_action(batch):  # the local actor's tanh-mean at the batch's observations
            with torch.no_grad():
                return 1.5 * torch.tanh(actor.module[0](batch.select("observation").clone())["loc"])

        set_loc(0.5)
        finetuner._sync_collector()
        known = collect()
        assert (known["action"] - 1.5 * math.tanh(0.5)).abs().max() < 0.05, known["action"][:3]  # both workers
        set_loc(-0.5)
        assert finetuner.train(known, env_steps)["updates"] > 0  # updates from loc = -0.5, then train sends them
        after = collect()
        assert (after["action"] - mean_action(after)).abs().max() < 0.05, "the workers play other weights than ours"
        assert after["action"].mean() < -0.5, after["action"][:3]
    finally:
        finetuner.close()
    with pytest.raises(TypeError, match="picklable callable"):
        finetune_dsrl(env_fn(), None, actor, loss, FinetuneSchedule(total_steps=8), collector_backend="ray")
