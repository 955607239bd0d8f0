import pytest
import torch

from postbc.losses import FlowMatchingLoss
from postbc.modules import FlowPolicy
from tests.contract import box_normalizer, check_policy_contract
from tests.loss_contract import check_loss_contract

D, A, H = 4, 2, 3


def small(normalizer=None, **kw):
    return FlowPolicy(D, A, horizon=H, normalizer=normalizer, width=32, num_blocks=1, **kw)


def test_contract():
    torch.manual_seed(0)
    check_policy_contract(small(box_normalizer(D, A)), small)


def test_euler_integrates_a_known_field():
    """With the oracle velocity of a point mass (x1 - x0 along straight lines) Euler is exact."""
    policy = small(num_steps=4)
    target = torch.rand(5, H, A) * 1.6 - 0.8
    policy.predict_velocity = lambda x, t, obs: (target - x) / (1 - t)  # noqa: E731
    out = policy.integrate(torch.zeros(5, D), torch.randn(5, H, A))
    torch.testing.assert_close(out, target, atol=1e-5, rtol=0)
    with pytest.raises(ValueError):
        small(num_steps=0)


def test_loss_contract():
    torch.manual_seed(0)
    check_loss_contract(FlowMatchingLoss(small(box_normalizer(D, A))), loss_key="loss_flow", train_steps=200)
