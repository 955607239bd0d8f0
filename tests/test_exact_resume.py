"""A DSRL run stopped anywhere (inside an episode too) and resumed in a fresh state equals the uninterrupted run, bit
for bit: weights, optimizer state, replay buffer, curve and logged statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from postbc.losses.dsrl import make_dsrl_na, make_dsrl_sac
from postbc.modules.diffusion import DiffusionPolicy
from postbc.train.checkpoint import load_checkpoint
from postbc.train.finetune_dsrl import finetune_dsrl
from postbc.train.schedule import FinetuneSchedule
from tests.test_dsrl import noise_env

SCHEDULE = FinetuneSchedule(total_steps=72, eval_every=24, eval_episodes=3, eval_seed=12345, checkpoint_every=6,
                            progress=False)  # fmt: skip
KW = dict(warmup_steps=12, utd_ratio=0.5, batch_size=8, frames_per_batch=1, seed=3)


def build(kind: str, seed: int):
    """A fresh policy, envs (3 decisions per episode: 6 steps, chunks of 2) and loss; ``seed`` sets their init."""
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    env = noise_env(policy, 2, max_steps=6, radius=0.9, seed=0)
    eval_env = noise_env(policy, 2, max_steps=6, radius=0.9, configs=list(range(1000, 1006)), seed=1)
    torch.manual_seed(seed)
    make = make_dsrl_na if kind == "na" else make_dsrl_sac
    actor, *_, loss = make(env, hidden=16, num_layers=1)
    return env, eval_env, actor, loss


def run(kind, path, **kw):
    env, eval_env, actor, loss = build(kind, kw.pop("init_seed", 0))
    torch.manual_seed(kw.pop("global_seed", 0))
    schedule = SCHEDULE.replace(checkpoint=path, stop_after=kw.pop("stop_after", None))
    out = finetune_dsrl(env, eval_env, actor, loss, schedule, **{**KW, **kw})
    return out, loss


def comparable(out):
    drop = {"wall_time_s"}
    return [{k: v for k, v in p.items() if k not in drop} for p in out["curve"]], [
        {k: v for k, v in h.items() if k not in drop} for h in out["history"]]


@pytest.mark.parametrize("kind", ["na", "sac"])
def test_stopped_inside_episodes_and_resumed_equals_the_uninterrupted_run(tmp_path, kind):
    ref, ref_loss = run(kind, tmp_path / "ref.pt")
    assert any(p["success_rate"] > 0 for p in ref["curve"]), "a curve of zeros"
    path = tmp_path / "cut.pt"
    stops = [7, 15, 26, 41, 55]  # env steps: inside episodes and inside the warm-up (each stops at the next checkpoint)
    for i, stop in enumerate(stops):  # the first call starts the run as the reference did; every later one resumes
        seeds = {} if i == 0 else {"init_seed": 100 + i, "global_seed": 200 + i}  # in another process's state
        out, _ = run(kind, path, stop_after=stop, **seeds)
        assert out["stopped"] and out["env_steps"] >= stop
    out, loss = run(kind, path, init_seed=999, global_seed=999)
    assert not out["stopped"] and out["env_steps"] == ref["env_steps"] and out["updates"] == ref["updates"]
    assert comparable(out) == comparable(ref)
    a, b = ref_loss.state_dict(), loss.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    ca, cb = load_checkpoint(tmp_path / "ref.pt"), load_checkpoint(path)
    assert_same(ca["finetuner"], cb["finetuner"], "finetuner")  # replay rows, optimizer moments, counters, ...
    stored = ca["finetuner"]["buffer"]["_storage"]["_storage"]["next.success"]
    assert stored.any() and not stored.all(), "the compared transitions hold both successes and failures"
    # checkpoints (and so the restarts) waited for episode ends: every episode runs on until it is done
    rows = ca["finetuner"]["buffer"]["_storage"]["_storage"]
    n = int(ca["finetuner"]["buffer"]["_storage"]["_len"])
    done, t = rows["next.done"][:n].flatten(), rows["step_count"][:n].flatten()
    t_next = rows["next.step_count"][:n].flatten()
    assert torch.equal(t[1:][~done[:-1]], t_next[:-1][~done[:-1]]), "an episode was cut by a checkpoint"
    assert_same(ca["rng"], cb["rng"], "rng")


def assert_same(a, b, where: str) -> None:
    """Equal nested dicts / lists of tensors and plain values, bit for bit; names the first entry that differs."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys {sorted(map(str, a))} vs {sorted(map(str, b))}"
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: lengths {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}/{i}")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), f"{where} differs"
    elif isinstance(a, np.ndarray):  # the RNG states of numpy
        assert np.array_equal(a, b), f"{where} differs"
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"
