"""Shared checks for every chunk BC loss (postbc.losses): keys, no mutation, gradients, pads, learning."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from postbc import keys


def chunk_batch(policy, batch: int = 16, seed: int = 0, pad_last: bool = True) -> TensorDict:
    """A fixed batch in env units: observations in the normalizer's range, targets in the action box."""
    gen = torch.Generator().manual_seed(seed)
    H, A, D = policy.horizon, policy.action_dim, policy.obs_dim
    norm = policy.normalizer
    obs = norm.denormalize_obs(torch.rand(batch, D, generator=gen) * 2 - 1)
    action = norm.denormalize_action(torch.rand(batch, H, A, generator=gen) * 1.6 - 0.8)
    is_pad = torch.zeros(batch, H, dtype=torch.bool)
    if pad_last and H > 1:
        is_pad[: batch // 2, -1] = True  # half the chunks run past the end of their episode
    return TensorDict({keys.OBSERVATION: obs, keys.ACTION: action, keys.ACTION_IS_PAD: is_pad}, batch_size=[batch])


def optimize(loss, batch, loss_key: str, *, steps: int, lr: float) -> list[float]:
    """``steps`` Adam steps of ``loss(batch)[loss_key]`` on the loss's parameters; the loss values, in order."""
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    values = []
    for _ in range(steps):
        opt.zero_grad()
        value = loss(batch)[loss_key]
        value.backward()
        opt.step()
        values.append(value.item())
    return values


def seeded(loss, batch, seed=0):
    torch.manual_seed(seed)
    return loss(batch)


def check_loss_contract(loss, *, loss_key: str, train_steps: int = 150, lr: float = 3e-3, decrease: float = 0.7):
    """Run every shared loss check on ``loss`` (built around a small policy)."""
    policy = loss.policy
    batch = chunk_batch(policy)

    # unknown key raises; set_keys redirects the target
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    loss.set_keys(action=keys.ACTION_TARGET)
    with pytest.raises(KeyError, match="action_target"):
        loss(batch)
    renamed = batch.clone().rename_key_(keys.ACTION, keys.ACTION_TARGET)
    torch.testing.assert_close(
        seeded(loss, renamed)[loss_key],
        seeded(loss, batch.clone().set(keys.ACTION_TARGET, batch[keys.ACTION]))[loss_key],
    )
    loss.set_keys(action=keys.ACTION)
    assert keys.ACTION in loss.in_keys

    # input not mutated; outputs: differentiable loss_*, detached diagnostics
    before = batch.clone()
    out = seeded(loss, batch)
    assert set(batch.keys(True, True)) == set(before.keys(True, True))
    assert (batch == before).all()
    assert out[loss_key].ndim == 0 and out[loss_key].requires_grad
    for k, v in out.items():
        if not k.startswith("loss_"):
            assert not v.requires_grad, f"diagnostic {k} must be detached"

    # gradients reach only the policy's parameters, never the normalizer's state
    assert not list(policy.normalizer.parameters()), "the normalizer must hold buffers only"
    policy_params = {id(p) for p in policy.parameters()}
    loss.zero_grad(set_to_none=True)
    out[loss_key].backward()
    got = [(n, p) for n, p in loss.named_parameters() if p.grad is not None]
    assert got and all(id(p) in policy_params for _, p in got)
    assert all(p.grad is not None for p in policy.parameters()), "every policy parameter should get a gradient"
    assert all(not b.requires_grad for b in policy.normalizer.buffers())

    # padded targets change nothing (same randomness), non-padded targets do
    garbage = batch.clone()
    pad = garbage[keys.ACTION_IS_PAD]
    assert pad.any(), "the batch needs padded entries for this check"
    act = garbage[keys.ACTION]
    act[pad] = act[pad] * 100 + 37.0
    assert torch.equal(seeded(loss, garbage)[loss_key], seeded(loss, batch)[loss_key])
    changed = batch.clone()
    changed[keys.ACTION][~pad] += 1.0
    assert not torch.equal(seeded(loss, changed)[loss_key], seeded(loss, batch)[loss_key])

    # the loss decreases on a fixed batch (same evaluation noise before and after)
    def evaluate():
        with torch.no_grad():
            return sum(float(seeded(loss, batch, s)[loss_key]) for s in range(4)) / 4

    start = evaluate()
    torch.manual_seed(123)
    optimize(loss, batch, loss_key, steps=train_steps, lr=lr)
    end = evaluate()
    assert end < decrease * start, f"{loss_key}: {start:.4f} -> {end:.4f} after {train_steps} steps"
    return start, end
