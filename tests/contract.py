"""Shared contract checks for every GBC policy family (docs/design.md, contract 1).

Each family's test file builds a small policy and calls :func:`check_policy_contract`; a policy that
fails here cannot be finetuned by DSRL, DPPO or Best-of-N.
"""

from __future__ import annotations

import io

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from postbc import keys
from postbc.data.normalizer import Normalizer


def box_normalizer(obs_dim: int, action_dim: int) -> Normalizer:
    """A non-trivial normalizer: action box [0, 10], observations in [-3, 5]."""
    return Normalizer(
        torch.full((obs_dim,), -3.0),
        torch.full((obs_dim,), 5.0),
        torch.zeros(action_dim),
        torch.full((action_dim,), 10.0),
    )


def observation_td(policy, batch: tuple[int, ...] = (5,), obs_history: int | None = None, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    shape = (*batch, obs_history, policy.obs_dim) if obs_history else (*batch, policy.obs_dim)
    return TensorDict({keys.OBSERVATION: torch.rand(shape, generator=gen) * 8 - 3}, batch_size=batch)


def check_policy_contract(policy, make_fresh, *, obs_history: int | None = None) -> None:
    """Keys and shapes, actions inside the box, same noise -> same action, sample shapes, state_dict round trip.

    ``make_fresh()`` builds a new instance of the same family and size (different random weights and
    an identity normalizer): loading ``policy``'s state dict into it must reproduce its actions.
    """
    H, A = policy.horizon, policy.action_dim
    norm = policy.normalizer
    for batch in [(5,), (2, 3)]:
        td = observation_td(policy, batch, obs_history)
        before = td.clone()
        out = policy(td.clone())
        action = out.get(keys.ACTION)
        assert action.shape == (*batch, H, A), f"{type(policy).__name__}: action shape {tuple(action.shape)}"
        assert torch.isfinite(action).all()
        assert (action >= norm.action_low - 1e-5).all() and (action <= norm.action_high + 1e-5).all(), (
            "actions must be clipped to the env action box"
        )
        assert (td == before).all(), "forward on a clone must not touch the caller's tensordict"
        samples = policy.sample(td, num_samples=4)
        assert samples.shape == (4, *batch, H, A), f"sample shape {tuple(samples.shape)}"
        assert (samples >= norm.action_low - 1e-5).all() and (samples <= norm.action_high + 1e-5).all()

    td = observation_td(policy, (6,), obs_history)
    if policy.supports_noise:
        noise = torch.randn(6, H, A, generator=torch.Generator().manual_seed(1))
        a1 = policy(td.clone().set(keys.NOISE, noise))[keys.ACTION]
        a2 = policy(td.clone().set(keys.NOISE, noise.clone()))[keys.ACTION]
        torch.testing.assert_close(a1, a2, rtol=0, atol=0)
        a3 = policy(td.clone().set(keys.NOISE, -noise))[keys.ACTION]
        assert not torch.allclose(a1, a3), "different noise should give a different action"
        torch.testing.assert_close(policy.decode(td[keys.OBSERVATION], noise), a1)

    # TorchRL's deterministic exploration type: the same observation gives the same action every call
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        d1, d2 = policy(td.clone())[keys.ACTION], policy(td.clone())[keys.ACTION]
        if policy.supports_noise:  # the mode of the initial noise, w = 0
            torch.testing.assert_close(d1, policy.decode(td[keys.OBSERVATION], torch.zeros(6, H, A)))
    torch.testing.assert_close(d1, d2, rtol=0, atol=0)

    # state_dict round trip, normalizer included
    state = policy.state_dict()
    assert any("normalizer" in k for k in state), "the normalizer must be saved with the policy"
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    fresh = make_fresh()
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    policy.eval()
    fresh.eval()
    torch.manual_seed(3)
    ref = policy(td.clone())[keys.ACTION]
    torch.manual_seed(3)
    got = fresh(td.clone())[keys.ACTION]
    torch.testing.assert_close(got, ref)
