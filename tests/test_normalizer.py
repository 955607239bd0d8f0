import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from postbc.data.normalizer import Normalizer


def demos():
    obs = torch.stack([torch.linspace(-2, 6, 50), torch.full((50,), 3.0)], -1)  # second dim constant
    act = torch.rand(50, 2, generator=torch.Generator().manual_seed(0)) * 4 + 1  # inside [1, 5]
    return TensorDict(observation=obs, action=act, batch_size=[50])


def test_action_range_comes_from_the_env_spec_not_the_demos():
    spec = Bounded(torch.zeros(2), torch.full((2,), 10.0), shape=(2,))
    norm = Normalizer.fit(demos(), action_spec=spec)
    torch.testing.assert_close(norm.normalize_action(torch.tensor([0.0, 10.0])), torch.tensor([-1.0, 1.0]))
    # a target beyond the demos' own range [1, 5] stays inside the reachable box
    assert norm.normalize_action(torch.tensor([8.0, 8.0])).abs().max() < 1


def test_observation_range_from_demos_and_constant_dims_are_safe():
    norm = Normalizer.fit(demos(), action_spec=None)
    x = norm.normalize_obs(demos()["observation"])
    torch.testing.assert_close(x[:, 0].min(), torch.tensor(-1.0))
    torch.testing.assert_close(x[:, 0].max(), torch.tensor(1.0))
    assert torch.all(x[:, 1] == 0), "a constant dim is centred with scale 1, never divided by ~0"
    assert norm.normalize_obs(torch.tensor([0.0, 4.0]))[1] == 1.0


def test_round_trip_on_chunks_and_histories():
    norm = Normalizer.fit(demos(), action_low=torch.tensor([0.0, -3.0]), action_high=torch.tensor([10.0, 3.0]))
    chunk = torch.randn(4, 3, 2)  # (B, H, A)
    torch.testing.assert_close(norm.denormalize_action(norm.normalize_action(chunk)), chunk)
    hist = torch.randn(4, 5, 2)  # (B, To, D)
    torch.testing.assert_close(norm.denormalize_obs(norm.normalize_obs(hist)), hist)


def test_state_dict_round_trip():
    norm = Normalizer.fit(demos())
    fresh = Normalizer.identity(2, 2)
    fresh.load_state_dict(norm.state_dict())
    x = torch.randn(3, 2)
    torch.testing.assert_close(fresh.normalize_obs(x), norm.normalize_obs(x))


def test_clip_and_errors():
    norm = Normalizer(torch.zeros(1), torch.ones(1), torch.zeros(2), torch.ones(2))
    assert norm.clip_action(torch.tensor([-1.0, 2.0])).tolist() == [0.0, 1.0]
    with pytest.raises(ValueError, match="last dim 3, expected 2"):
        norm.normalize_action(torch.zeros(3))
    with pytest.raises(KeyError, match="action"):
        Normalizer.fit(TensorDict(observation=torch.zeros(3, 1), batch_size=[3]))
    with pytest.raises(ValueError, match="action_high < action_low"):
        Normalizer(torch.zeros(1), torch.ones(1), torch.ones(1), torch.zeros(1))
