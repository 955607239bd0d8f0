"""Generative policies keep both modes of a bimodal expert; regression averages them.

Data: observation s = -1 has two equally likely actions a = +-0.8 (normalized units); s = +1 has the
single action a = 0.3. Measured on this setup (width 64 x 2, 1000 steps, seeds 0 and 1): diffusion (DDIM-8)
put 41% / 57% on the two modes with 2% in the band |a| < 0.4, flow (Euler-10) 48-49% / 50-52% with ~1%;
regression puts 100% in the band. ~20 s for the three trainings on a loaded 2-core box (one thread).
A policy that ignores its noise, or averages, fails the >= 30% per mode check; a blurry one fails the
< 15% middle band check.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from postbc import keys
from postbc.losses import DiffusionLoss, FlowMatchingLoss, RegressionLoss
from postbc.modules import DiffusionPolicy, FlowPolicy, RegressionPolicy
from postbc.train import pretrain

N = 2048
pytestmark = pytest.mark.learning  # every test reads policies trained in the module fixture (~10 s)

STEPS = 800


def bimodal_buffer(seed: int = 0) -> TensorDictReplayBuffer:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.where(torch.rand(N, 1, generator=gen) < 0.5, -1.0, 1.0)  # (N, 1)
    sign = torch.where(torch.rand(N, 1, generator=gen) < 0.5, -1.0, 1.0)
    action = torch.where(obs < 0, 0.8 * sign, torch.full_like(obs, 0.3)).unsqueeze(-1)  # (N, H=1, A=1)
    data = TensorDict({keys.OBSERVATION: obs, keys.ACTION: action}, batch_size=[N])
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(N), batch_size=256, generator=torch.Generator().manual_seed(seed)
    )
    buffer.extend(data)
    return buffer


FAMILIES = {
    "diffusion": (lambda: DiffusionPolicy(1, 1, width=64, num_blocks=2), DiffusionLoss),
    "flow": (lambda: FlowPolicy(1, 1, width=64, num_blocks=2), FlowMatchingLoss),
    "regression": (lambda: RegressionPolicy(1, 1, width=64, num_blocks=2), RegressionLoss),
}


@pytest.fixture(scope="module")
def trained():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny nets: threads only add overhead (and stall on a loaded box)
    out = {}
    for name, (make, Loss) in FAMILIES.items():
        torch.manual_seed(0)
        policy = make()
        pretrain(Loss(policy), bimodal_buffer(), steps=STEPS, lr=3e-3, warmup_steps=50, progress=False)
        torch.manual_seed(1)
        td = TensorDict(observation=torch.tensor([[-1.0], [1.0]]), batch_size=[2])
        with torch.no_grad():
            out[name] = policy.eval().sample(td, 1000)[..., 0, 0]  # (1000, 2)
    torch.set_num_threads(threads)
    return out


def fractions(a: torch.Tensor) -> tuple[float, float, float]:
    return float((a > 0.4).float().mean()), float((a < -0.4).float().mean()), float((a.abs() < 0.4).float().mean())


@pytest.mark.learning
@pytest.mark.parametrize("name", ["diffusion", "flow"])
def test_generative_policies_keep_both_modes(trained, name):
    a = trained[name]
    up, down, middle = fractions(a[:, 0])
    assert up >= 0.3 and down >= 0.3, f"{name}: modes {up:.2f} / {down:.2f}"
    assert middle < 0.15, f"{name}: {middle:.2f} of the mass between the modes"
    # conditioning works: the unimodal observation gets its single action
    assert float(((a[:, 1] - 0.3).abs() < 0.15).float().mean()) > 0.9


def test_regression_collapses_to_the_mean(trained):
    a = trained["regression"]
    up, down, middle = fractions(a[:, 0])
    assert middle > 0.99 and abs(float(a[:, 0].mean())) < 0.2
    assert (a[:, 1] - 0.3).abs().max() < 0.1
