"""``device=`` through the library: forward passes on the meta device; the training entry points place what they build.

Meta tensors have shapes and no data, so a forward pass whose parameters and inputs are on ``"meta"`` fails on any
tensor the code makes on the CPU (a device mismatch) and runs to the end otherwise: what a GPU run needs, checked
without a GPU. TorchRL's losses cannot be moved to meta (their ``TensorDictParams`` refuse a meta ``set_data``), so
the finetuners are checked with ``device="cpu"`` given explicitly: they must place the loss, the replay buffer and
the collector there, and give the numbers of the run without ``device``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ValueOperator

from postbc.devices import OnDevice, module_device, place
from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.losses import DiffusionLoss, FlowMatchingLoss, GaussianNLLLoss, RegressionLoss, TokenLoss
from postbc.losses.best_of_n import best_of_n_loss
from postbc.losses.dppo import DPPOLoss
from postbc.losses.dsrl import make_dsrl_na, make_dsrl_sac
from postbc.modules import (
    DiffusionPolicy,
    FlowPolicy,
    GaussianRegressionPolicy,
    RegressionPolicy,
    TokenPolicy,
)
from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble
from postbc.modules.dppo import DiffusionChainActor
from postbc.posterior.ensemble import PosteriorEnsemble
from postbc.train.dsrl_policies import GaussianNoisePolicy
from postbc.train.dsrl_replay import make_replay_buffer
from postbc.train.finetune_best_of_n import finetune_best_of_n
from postbc.train.finetune_dppo import finetune_dppo
from postbc.train.finetune_dsrl import DSRLFinetuner, finetune_dsrl
from postbc.train.finetune_filtered_bc import FilteredBCFinetuner, finetune_filtered_bc
from postbc.train.pretrain import pretrain
from postbc.train.schedule import FinetuneSchedule
from postbc.transforms import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction, decode_executed

META = torch.device("meta")
CPU = torch.device("cpu")

POLICIES = {
    "diffusion": lambda: DiffusionPolicy(3, 2, horizon=2, width=16, num_blocks=1, num_inference_steps=2),
    "flow": lambda: FlowPolicy(3, 2, horizon=2, width=16, num_blocks=1, num_steps=2),
    "regression": lambda: RegressionPolicy(3, 2, horizon=2, width=16, num_blocks=1),
    "gaussian_regression": lambda: GaussianRegressionPolicy(3, 2, horizon=2, width=16, num_blocks=1),
    "tokens": lambda: TokenPolicy(3, 2, horizon=2, width=16),
}
LOSSES = {
    "diffusion": DiffusionLoss,
    "flow": FlowMatchingLoss,
    "regression": RegressionLoss,
    "gaussian_regression": GaussianNLLLoss,
    "tokens": TokenLoss,
}


def meta_batch(b: int = 4, padded: bool = True) -> TensorDict:
    data = {"observation": torch.randn(b, 3, device=META), "action": torch.rand(b, 2, 2, device=META)}
    if padded:
        data["action_is_pad"] = torch.zeros(b, 2, dtype=torch.bool, device=META)
    return TensorDict(data, batch_size=[b])


def assert_all_on(td, device: torch.device) -> None:
    wrong = {k: v.device for k, v in td.items(True, True) if torch.is_tensor(v) and v.device != device}
    assert not wrong, f"entries off {device}: {wrong}"


# ------------------------------------------------------------------ forward passes on the meta device
@pytest.mark.parametrize("family", sorted(POLICIES))
@pytest.mark.parametrize("mode", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC])
def test_policy_acts_on_meta(family, mode):
    policy = POLICIES[family]().to(META)
    with set_exploration_type(mode):
        out = policy(TensorDict(observation=torch.randn(4, 3, device=META), batch_size=[4]))
    assert out["action"].shape == (4, 2, 2)
    assert_all_on(out, META)


@pytest.mark.parametrize("family", sorted(LOSSES))
@pytest.mark.parametrize("padded", [True, False])
def test_bc_loss_forward_and_backward_on_meta(family, padded):
    loss = LOSSES[family](POLICIES[family]()).to(META)
    out = loss(meta_batch(padded=padded))
    assert_all_on(out, META)  # the statistics too ("pad_fraction" of an unpadded batch)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert all(p.grad is None or p.grad.device == META for p in loss.parameters())


def test_dppo_chain_actor_samples_on_meta():
    actor = DiffusionChainActor(POLICIES["diffusion"](), finetune_steps=2).to(META)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(TensorDict(observation=torch.randn(4, 3, device=META), batch_size=[4]))
    assert out["chain"].shape[:2] == (4, 3)
    assert_all_on(out, META)


def test_posterior_ensemble_built_on_meta_predicts_there():
    ens = PosteriorEnsemble(3, 4, num_members=4, hidden_sizes=(8,), device="meta")
    assert {p.device for p in ens.parameters()} == {META}
    assert {b.device for b in ens.buffers()} == {META}  # the normalizer's too
    out = ens(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))  # CPU observations are moved to it
    assert out["action_mean"].device == META and out["action_cov"].shape == (5, 4, 4)


def test_posterior_ensemble_fit_moves_it_to_device():
    ens = PosteriorEnsemble(3, 2, num_members=4, hidden_sizes=(8,))
    demos = TensorDict(observation=torch.randn(20, 3), action=torch.randn(20, 2), episode=torch.arange(20) // 5,
                       batch_size=[20])  # fmt: skip
    with pytest.raises((RuntimeError, NotImplementedError)) as err:  # meta has no data to resample from
        ens.fit(demos, steps=2, progress=False, device="meta")
    assert "same device" not in str(err.value)
    assert {p.device for p in ens.parameters()} == {META}


class _RecordingDecoder(nn.Module):
    """A noise policy stand-in with its parameter on meta: records where ``decode`` ran, returns a CPU chunk."""

    supports_noise, horizon, action_dim = True, 2, 2

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(1, device=META))
        self.seen: list[torch.device] = []

    def decode(self, observation, noise):
        self.seen += [observation.device, noise.device]
        return torch.zeros(noise.shape)


def test_decode_executed_runs_on_the_policy_device_and_returns_on_the_callers():
    policy = _RecordingDecoder()
    chunk = decode_executed(policy, torch.zeros(5, 3), torch.zeros(5, 4), 1)
    assert policy.seen == [META, META]
    assert chunk.device == CPU and chunk.shape == (5, 2)


def test_decode_executed_on_meta_end_to_end():
    policy = POLICIES["diffusion"]().to(META)
    chunk = decode_executed(policy, torch.randn(5, 3, device=META), torch.randn(5, 4, device=META), 1)
    assert chunk.device == META and chunk.shape == (5, 2)


def test_noise_draws_come_from_the_given_cpu_generator_on_any_device():
    """A CPU generator draws the noise on the CPU (what a CUDA device requires) and the noise is then moved."""
    gen = torch.Generator().manual_seed(0)
    before = gen.get_state()
    out = GaussianNoisePolicy(4, generator=gen)(TensorDict(observation=torch.zeros(3, 2, device=META),
                                                           batch_size=[3]))  # fmt: skip
    assert out["action"].device == META
    assert not torch.equal(gen.get_state(), before)  # drawn from the generator, not from meta's nothing


def test_distill_pairs_draw_from_a_cpu_generator_for_a_meta_decoder():
    env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
    env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, width=16, num_blocks=1)))
    *_, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    loss.policy.to(META)
    gen = torch.Generator().manual_seed(0)
    before = gen.get_state()
    td = loss.distill_pairs(TensorDict(observation=torch.zeros(3, 2, device=META), batch_size=[3]), generator=gen)
    assert td["distill_noise"].device == META and td["distill_chunk"].device == META
    assert not torch.equal(gen.get_state(), before)


# ------------------------------------------------------------------ crossing devices at the policy
class _RecordingPolicy(TensorDictModuleBase):
    """Parameters on meta; writes a CPU action of the env's shape and records where its input was."""

    def __init__(self, action_shape) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(1, device=META))
        self.action_shape, self.seen = tuple(action_shape), []
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, td):
        self.seen.append(td["observation"].device)  # a meta action could not be copied back: write a CPU one
        return td.clear_device_().set("action", torch.zeros(*td.batch_size, *self.action_shape))


def test_on_device_moves_the_inputs_and_writes_back():
    policy = _RecordingPolicy((2,))
    td = TensorDict(observation=torch.ones(3, 2), other=torch.ones(3), batch_size=[3])
    out = OnDevice(policy)(td)
    assert out is td and policy.seen == [META]
    assert td["action"].device == CPU and td["observation"].device == CPU and "other" in td.keys()
    assert OnDevice(policy).device == META and module_device(policy) == META


def test_evaluate_runs_a_policy_on_its_device_beside_a_cpu_env():
    env = ContextualBandit(max_steps=2)
    policy = _RecordingPolicy(env.action_spec.shape)
    out = evaluate(policy, env, 2, progress=False)
    assert out["num_episodes"] == 2 and policy.seen and set(policy.seen) == {META}


def test_place():
    lin = nn.Linear(2, 2)
    assert place(lin, None) == CPU and lin.weight.device == CPU
    assert place(lin, "meta") == META and lin.weight.device == META


# ------------------------------------------------------------------ pretraining
def _buffer(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    data = TensorDict(observation=torch.randn(64, 3, generator=g), action=torch.rand(64, 1, 2, generator=g) * 2 - 1,
                      batch_size=[64])  # fmt: skip
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16,
                                generator=torch.Generator().manual_seed(seed))  # fmt: skip
    rb.extend(data)
    return rb


def _pretrained(device):
    torch.manual_seed(0)
    loss = DiffusionLoss(DiffusionPolicy(3, 2, horizon=1, width=16, num_blocks=1))
    stats = pretrain(loss, _buffer(), steps=6, progress=False, **({} if device is None else {"device": device}))
    return loss, stats


def test_pretrain_with_device_cpu_is_the_run_without_it():
    (a, sa), (b, sb) = _pretrained(None), _pretrained("cpu")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert sa["loss_diffusion"] == sb["loss_diffusion"]


def test_pretrain_moves_the_loss_to_device():
    loss = DiffusionLoss(DiffusionPolicy(3, 2, horizon=1, width=16, num_blocks=1))
    assert pretrain(loss, _buffer(), steps=4, stop_after=0, progress=False, device="meta")["step"] == 0
    assert {p.device for p in loss.parameters()} == {META}


def test_pretrain_trains_on_device_with_a_cpu_buffer():
    """A meta run gets through the forward and backward of its first step on meta and stops where a value is read."""
    loss = DiffusionLoss(DiffusionPolicy(3, 2, horizon=1, width=16, num_blocks=1))
    with pytest.raises(RuntimeError, match="meta") as err:
        pretrain(loss, _buffer(), steps=4, progress=False, device="meta")
    assert "same device" not in str(err.value)
    assert all(p.grad is not None and p.grad.device == META for p in loss.parameters() if p.requires_grad)


# ------------------------------------------------------------------ finetuners
def _noise_env(seed=0, configs=None):
    env = TransformedEnv(ContextualBandit(max_steps=4, configs=configs, seed=seed), ExecuteChunk(2))
    torch.manual_seed(0)
    return env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)))


def _dsrl_run(device, na=False):
    torch.manual_seed(0)
    env, eval_env = _noise_env(0), _noise_env(1, range(100, 110))
    if na:
        actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    else:
        actor, _, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    kwargs = {} if device is None else {"device": device}
    schedule = FinetuneSchedule(total_steps=16, eval_every=8, eval_episodes=2, eval_seed=12345, progress=False)
    out = finetune_dsrl(env, eval_env, actor, loss, schedule, warmup_steps=8, batch_size=8, **kwargs)
    return loss, out


@pytest.mark.parametrize("na", [False, True], ids=["sac", "na"])
def test_finetune_dsrl_with_device_cpu_is_the_run_without_it(na):
    (a, oa), (b, ob) = _dsrl_run(None, na), _dsrl_run("cpu", na)
    assert oa["updates"] == ob["updates"] > 0
    assert [p["success_rate"] for p in oa["curve"]] == [p["success_rate"] for p in ob["curve"]]
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_dsrl_finetuner_places_loss_buffer_and_collector():
    env = _noise_env()
    actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    ft = DSRLFinetuner(env, actor, loss, batch_size=4, buffer_size=16, device="cpu")
    assert ft.device == CPU and ft.buffer.storage.device == CPU
    ft.start(0)
    try:
        assert torch.device(ft.collector.policy_device) == CPU and torch.device(ft.collector.env_device) == CPU
        assert ft.collector.policy is ft.behaviour  # on its device already: TorchRL acts with it, not a copy
    finally:
        ft.close()
    with pytest.raises(ValueError, match="collector_backend='local'"):
        DSRLFinetuner(lambda: _noise_env(), actor, loss, device="cpu", collector_backend="ray")


def test_make_replay_buffer_device():
    assert make_replay_buffer(8, 2).storage.device == CPU
    rb = make_replay_buffer(8, 2, device="meta")
    assert rb.storage.device == META


def _dppo_pieces(**collector_kwargs):
    torch.manual_seed(0)
    env = TransformedEnv(ContextualBandit(seed=0), ExecuteChunk(1, gamma=0.9))
    actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2),
                                finetune_steps=2)  # fmt: skip
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    collector = Collector(env, actor, frames_per_batch=16, total_frames=-1, auto_register_policy_transforms=False,
                          **collector_kwargs)  # fmt: skip
    collector.set_seed(0)
    return DPPOLoss(actor, critic), collector


def _dppo_run(device):
    torch.manual_seed(0)
    env = TransformedEnv(ContextualBandit(seed=0), ExecuteChunk(1, gamma=0.9))
    actor = DiffusionChainActor(DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2),
                                finetune_steps=2)  # fmt: skip
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    loss = DPPOLoss(actor, critic)
    schedule = FinetuneSchedule(total_steps=32, eval_every=16, eval_episodes=2, progress=False)
    out = finetune_dppo(env, loss, schedule, frames_per_batch=16, seed=0, gamma=0.9, minibatch_size=8, num_epochs=1,
                        eval_env=ContextualBandit(seed=1),
                        **({} if device is None else {"device": device}))  # fmt: skip
    return loss, out


def test_finetune_dppo_with_device_cpu_is_the_run_without_it():
    (a, oa), (b, ob) = _dppo_run(None), _dppo_run("cpu")
    assert oa["updates"] == ob["updates"] > 0
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_finetune_dppo_refuses_a_collector_on_another_device():
    """The old form (the caller's collector): one that does not run the actor on ``device`` is refused."""
    loss, collector = _dppo_pieces()
    with pytest.warns(DeprecationWarning, match="finetune_dppo"), pytest.raises(ValueError, match="policy_device="):
        finetune_dppo(loss, collector, FinetuneSchedule(total_steps=16, progress=False), device="cpu")
    collector.shutdown()


def _best_of_n_run(device):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, width=16, num_blocks=1, num_inference_steps=2)
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    loss = best_of_n_loss(q, v)
    actor = BestOfNActor(policy, LossQEnsemble(loss), num_samples=4)
    env = TransformedEnv(ContextualBandit(seed=0), ExecuteChunk(1, gamma=0.9))
    schedule = FinetuneSchedule(total_steps=32, eval_every=16, eval_episodes=2, progress=False)
    out = finetune_best_of_n(env, actor, loss, schedule, frames_per_batch=16, buffer_size=100, batch_size=8, seed=0,
                             gamma=0.9, eval_env=ContextualBandit(seed=1),
                             **({} if device is None else {"device": device}))  # fmt: skip
    return loss, out


def test_finetune_best_of_n_with_device_cpu_is_the_run_without_it():
    (a, oa), (b, ob) = _best_of_n_run(None), _best_of_n_run("cpu")
    assert oa["updates"] == ob["updates"] > 0
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def _filtered_bc_run(device):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    schedule = FinetuneSchedule(total_steps=32, eval_episodes=4, progress=False)
    out = finetune_filtered_bc(ContextualBandit(configs=range(1000, 2000)), DiffusionLoss(policy), schedule,
                               episodes_per_round=16, updates_per_round=3,
                               eval_env=ContextualBandit(configs=range(5000, 5100)),
                               **({} if device is None else {"device": device}))  # fmt: skip
    return policy, out


def test_finetune_filtered_bc_with_device_cpu_is_the_run_without_it():
    (a, oa), (b, ob) = _filtered_bc_run(None), _filtered_bc_run("cpu")
    assert [p["success_rate"] for p in oa["curve"]] == [p["success_rate"] for p in ob["curve"]]
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_filtered_bc_rolls_out_through_the_device_crossing():
    loss = DiffusionLoss(DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2))
    ft = FilteredBCFinetuner(loss, ContextualBandit(), device="cpu")
    assert ft.device == CPU and isinstance(ft.actor.actor, OnDevice) and ft.actor.actor.device == CPU


@pytest.mark.skipif(torch.cuda.is_available(), reason="the smoke run itself would run on the GPU")
def test_gpu_smoke_exits_cleanly_without_cuda(capsys):
    from benchmarks import gpu_smoke

    assert gpu_smoke.main([]) == 0
    assert "skipped, CUDA is not available" in capsys.readouterr().out
