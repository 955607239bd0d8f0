"""torchrun with 2 gloo processes: DDP pretraining and the sharded ensemble give one process's numbers.

``benchmarks/ddp_pretrain.py`` runs the chain (bandit demos -> ensemble with its members split across
ranks -> 50 DDP steps of diffusion pretraining on posterior-noised targets, 2 ranks x B/2 rows) under
torchrun; the same function runs here in one process on B rows. Cov(s) must match to 1e-6 and the
weights to 1e-5, and the one-process run on B/2 rows (what a rank would do alone, without the gradient
average) must not.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from benchmarks import ddp_pretrain
from postbc.distributed.ddp import init_from_env, member_range, shard_rows

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def world_of_one(tmp_path):
    init_from_env(init_method=f"file://{tmp_path}/rendezvous")
    yield
    dist.destroy_process_group()


@pytest.mark.learning
def test_ddp_pretraining_and_sharded_ensemble_match_one_process(tmp_path, world_of_one):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "benchmarks.ddp_pretrain", "--out", str(tmp_path / "ddp")]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the one-process runs here while the ranks start (most of their time is importing torch and torchrl)
    one = ddp_pretrain.run(tmp_path / "one")
    half = ddp_pretrain.run(tmp_path / "half", batch_size=one["batch_size"] // 2)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-3000:]
    two = torch.load(tmp_path / "ddp" / "world2.pt", weights_only=True)
    assert two["world"] == 2
    diff = ddp_pretrain.max_abs_diff(one, two)
    assert diff["cov"] <= 1e-6, diff
    assert diff["raw"] <= 1e-5 and diff["ema"] <= 1e-5, diff
    assert float(one["cov"].diagonal(dim1=-2, dim2=-1).sum(-1).mean()) > 1e-4, "a degenerate (zero) posterior"
    # a rank alone (B/2 rows, no gradient average) lands elsewhere: the tolerance above can fail
    assert ddp_pretrain.max_abs_diff(half, two)["raw"] > 1e-3


def test_member_ranges_cover_the_ensemble_once():
    for k, world in ((8, 2), (7, 3), (3, 3)):
        ranges = [member_range(k, rank=r, world=world) for r in range(world)]
        assert ranges[0][0] == 0 and ranges[-1][1] == k
        assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
        assert max(h - lo for lo, h in ranges) - min(h - lo for lo, h in ranges) <= 1
    with pytest.raises(ValueError, match="2 members cannot be shared by 3 ranks"):
        member_range(2, rank=0, world=3)


def test_data_parallel_needs_a_group_and_an_even_batch():
    from tensordict import TensorDict

    from postbc.losses import DiffusionLoss
    from postbc.modules import DiffusionPolicy
    from postbc.train import pretrain

    with pytest.raises(ValueError, match="a batch of 5 rows does not split over 2 ranks"):
        shard_rows(TensorDict(observation=torch.zeros(5, 2), batch_size=[5]), 0, 2)
    loss = DiffusionLoss(DiffusionPolicy(2, 2, horizon=1, width=8, num_blocks=1))
    with pytest.raises(RuntimeError, match="launch with torchrun"):
        pretrain(loss, None, steps=1, data_parallel=True, progress=False)
