"""ObservationNoise: N(0, std^2) on an env's observations (reset and step) and on a replay buffer's samples."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv

from postbc.transforms import ObservationNoise, smoothing_pair


def paired_rollouts(std: float, seed: int = 0, steps: int = 200):
    noisy = GymEnv("Pendulum-v1").append_transform(ObservationNoise(std, seed=seed))
    clean = GymEnv("Pendulum-v1")
    noisy.set_seed(3)
    clean.set_seed(3)
    actions = torch.linspace(-2, 2, steps).unsqueeze(-1)  # the same open-loop actions for both
    out = []
    for env in (noisy, clean):
        td, rows = env.reset(), []
        for a in actions:
            td["action"] = a
            td = env.step(td)
            rows.append(td["next", "observation"])
            td = td["next"].exclude("reward", "done", "terminated", "truncated")
        out.append(torch.stack(rows))  # (T, 3)
    return out


def test_env_observations_carry_noise_of_the_given_std_and_the_dynamics_do_not():
    noisy, clean = paired_rollouts(0.1)
    diff = noisy - clean  # (T, 3): the noise alone, since the env's state never sees it
    assert abs(diff.std().item() - 0.1) < 0.01 and abs(diff.mean().item()) < 0.01  # 600 draws: se ~0.003
    assert torch.equal(*paired_rollouts(0.0)), "std 0 must be the identity"


def test_reset_is_noised_and_a_seed_reproduces_the_draws():
    env = GymEnv("Pendulum-v1").append_transform(ObservationNoise(0.2, seed=5))
    env.set_seed(0)
    clean = GymEnv("Pendulum-v1")
    clean.set_seed(0)
    assert not torch.equal(env.reset()["observation"], clean.reset()["observation"])
    first, second = paired_rollouts(0.1, seed=7)[0], paired_rollouts(0.1, seed=7)[0]
    assert torch.equal(first, second)
    assert not torch.equal(first, paired_rollouts(0.1, seed=8)[0])


def test_buffer_samples_are_noised_and_the_storage_is_not():
    train, run = smoothing_pair(0.5, seed=1)
    assert train.std == run.std == 0.5 and train.seed != run.seed
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(256), batch_size=256, transform=train)
    rb.extend(TensorDict(observation=torch.zeros(256, 3), action=torch.ones(256, 1), batch_size=[256]))
    sample = rb.sample()
    assert abs(sample["observation"].std().item() - 0.5) < 0.05 and torch.equal(sample["action"], torch.ones(256, 1))
    assert torch.equal(rb.storage.get(torch.arange(256))["observation"], torch.zeros(256, 3))


def test_generator_state_round_trips_and_bad_std_is_refused():
    a = ObservationNoise(0.3, seed=2)
    a._apply_transform(torch.zeros(5))
    b = ObservationNoise(0.3, seed=99)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a._apply_transform(torch.zeros(4)), b._apply_transform(torch.zeros(4)))
    with pytest.raises(ValueError, match="std must be >= 0"):
        ObservationNoise(-0.1)


def test_per_entry_std_noises_each_entry_by_its_own_std():
    """Push-T-like units: std (2, 0, 0.02) moves entry 0 by ~2, leaves entry 1 exact and entry 2 by ~0.02."""
    noise = ObservationNoise([2.0, 0.0, 0.02], seed=0)
    moved = noise._apply_transform(torch.zeros(20_000, 3))  # (N, 3)
    assert torch.equal(moved[:, 1], torch.zeros(20_000))
    assert moved[:, 0].std().item() == pytest.approx(2.0, rel=0.03)
    assert moved[:, 2].std().item() == pytest.approx(0.02, rel=0.03)
    assert noise.std == (2.0, 0.0, 0.02)
    assert torch.equal(ObservationNoise([0.0, 0.0])._apply_transform(torch.ones(4, 2)), torch.ones(4, 2))
    with pytest.raises(ValueError, match="2 stds for an observation of shape"):
        ObservationNoise([1.0, 1.0])._apply_transform(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="std must be >= 0"):
        ObservationNoise([1.0, -1.0])
    train, run = smoothing_pair([1.0, 0.5], seed=3)
    assert train.std == run.std == (1.0, 0.5) and train.seed != run.seed
