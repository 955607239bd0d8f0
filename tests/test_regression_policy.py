import torch
from tensordict import TensorDict

from postbc.losses import GaussianNLLLoss, RegressionLoss
from postbc.modules import GaussianRegressionPolicy, RegressionPolicy
from tests.contract import box_normalizer, check_policy_contract
from tests.loss_contract import check_loss_contract

D, A, H = 4, 2, 3


def small(normalizer=None):
    return RegressionPolicy(D, A, horizon=H, normalizer=normalizer, width=32, num_blocks=1)


def small_gauss(normalizer=None):
    return GaussianRegressionPolicy(D, A, horizon=H, normalizer=normalizer, width=32, num_blocks=1)


def test_contract():
    torch.manual_seed(0)
    check_policy_contract(small(box_normalizer(D, A)), small)
    check_policy_contract(small_gauss(box_normalizer(D, A)), small_gauss)


def test_deterministic_and_gaussian_samples():
    torch.manual_seed(0)
    td = TensorDict(observation=torch.rand(3, D), batch_size=[3])
    det = small().sample(td, 5)
    assert det.shape == (5, 3, H, A) and (det == det[:1]).all()
    gauss = small_gauss().sample(td, 5)
    assert not (gauss == gauss[:1]).all()
    assert not RegressionPolicy.supports_noise and not GaussianRegressionPolicy.supports_noise


def test_loss_contract():
    torch.manual_seed(0)
    check_loss_contract(RegressionLoss(small(box_normalizer(D, A))), loss_key="loss_regression")
    torch.manual_seed(0)
    # the NLL can go negative, so a ratio means nothing: require an absolute drop instead
    loss = GaussianNLLLoss(small_gauss(box_normalizer(D, A)))
    start, end = check_loss_contract(loss, loss_key="loss_nll", decrease=1.0)
    assert end < start - 0.5, f"NLL {start:.3f} -> {end:.3f}"
