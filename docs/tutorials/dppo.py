"""Finetune a weak pretrained diffusion policy with DPPO: PPO over its denoising chain, on TorchRL pieces.

The contextual bandit (``postbc.envs.bandit``) shows a context on the unit circle; an action that lands
in a small disc succeeds. The demonstrator hits the disc only 15% of the time and otherwise goes to the
opposite side, so the pretrained policy succeeds 1-5% of the time: a weak policy with the right mode in
its support, which is what finetuning needs. ``DiffusionChainActor`` exposes the denoising chain as a
per-step Gaussian policy (so TorchRL's ``ClipPPOLoss`` machinery applies, through its subclass
``DPPOLoss``); ``finetune_dppo(env, loss, schedule, ...)`` runs it in a stock TorchRL ``Collector`` that it
builds on an env with :class:`~postbc.transforms.ExecuteChunk` (one env step executes a whole chunk), and the
shared driver owns the env-step budget, evaluation and checkpoints. The last section trains the same chain
with stock TorchRL pieces only, in a loop written out: ``ClipPPOLoss``, ``GAE``, a ``Collector`` and a replay
buffer of minibatches.
"""

import math

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.losses import DiffusionLoss
from postbc.losses.dppo import DPPOLoss
from postbc.modules import DiffusionPolicy
from postbc.modules.dppo import DiffusionChainActor
from postbc.train import FinetuneSchedule, pretrain
from postbc.train.finetune_dppo import finetune_dppo
from postbc.transforms import ExecuteChunk

torch.manual_seed(0)
RADIUS = 0.15


def train_env():  # 16 bandits stepped in-process, so the policy decodes 16 contexts per call
    def make(i):  # ExecuteChunk goes on each env, before batching
        bandit = ContextualBandit(radius=RADIUS, max_steps=1, configs=range(1000 + 100 * i, 1100 + 100 * i), seed=i)
        return TransformedEnv(bandit, ExecuteChunk(1, gamma=0.9))

    return SerialEnv(16, [lambda i=i: make(i) for i in range(16)])


def eval_env():  # held-out contexts
    return ContextualBandit(radius=RADIUS, max_steps=1, configs=range(5000, 5200), seed=123)


# 1. A weak pretrained policy: 15% of the demos in the disc, the rest at the opposite point.
demos = ContextualBandit(radius=RADIUS).weak_demos(2000, good_fraction=0.15, noise=0.05)  # action [n, 2]
obs, action, n = demos["observation"], demos["action"], demos.shape[0]
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=256)
buffer.extend(TensorDict(observation=obs, action=action.unsqueeze(1), batch_size=[n]))  # action [n, H=1, A=2]
policy = DiffusionPolicy(2, 2, horizon=1, width=64, num_blocks=2, num_inference_steps=8)
pretrain(DiffusionLoss(policy), buffer, steps=800, lr=3e-3, ema=False, progress=False)

# 2. DPPO: the denoising chain as a per-step Gaussian policy (DiffusionChainActor), PPO with one clipped
#    ratio per (sample, denoising step) and a TorchRL ValueOperator critic; GAE discounts by gamma ** h.
actor = DiffusionChainActor(policy, finetune_steps=8)  # finetunes a copy; `policy` stays the pretrained one
critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[64, 64]), in_keys=["observation"])
schedule = FinetuneSchedule(total_steps=768, eval_every=768, eval_episodes=50, progress=False)
dppo = finetune_dppo(train_env(), DPPOLoss(actor, critic, clip_epsilon=(0.1, 0.2)), schedule, frames_per_batch=256,
                     num_epochs=8, minibatch_size=64, actor_lr=1e-3, critic_lr=1e-3, gamma=0.9,
                     eval_env=eval_env())  # fmt: skip
print("DPPO        ", " -> ".join(f"{p['success_rate']:.2f} @ {p['env_steps']}" for p in dppo["curve"]))

# 3. What a wrong integration would fail: the lift, finite losses, chunks inside the env's action spec.
env = train_env()
check_env_specs(env)
assert dppo["curve"][-1]["success_rate"] > dppo["curve"][0]["success_rate"] + 0.2, dppo["curve"]
losses = {k: v for k, v in dppo["curve"][-1].items() if k.startswith("loss_")}
assert losses and all(math.isfinite(v) for v in losses.values()), losses
steps = env.rollout(2, actor, break_when_any_done=False)  # [16, 2]: the finetuned actor's chunks fit the spec
assert all(env.action_spec.is_in(steps["action"][:, t]) for t in range(2))

# 4. The same chain under stock TorchRL PPO, in a loop of one's own. ClipPPOLoss reads the actor's
#    "action_log_prob", the mean of the per-step log-probs over the finetuned steps (one ratio per chunk),
#    and its entropy bonus reads the chain's Gaussians (fixed by min_std: no gradient). TorchRL's GAE runs
#    on the collector's [envs, time] batch; the loss gets flat minibatches, over which its statistics reduce.
torch.manual_seed(1)
ppo_actor = DiffusionChainActor(policy, finetune_steps=8)
ppo_critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[64, 64]), in_keys=["observation"])
ppo = ClipPPOLoss(ppo_actor, ppo_critic, normalize_advantage=True)
gae = GAE(gamma=0.9, lmbda=0.95, value_network=ppo_critic)
optim = torch.optim.Adam(ppo.parameters(), lr=3e-4)
minibatches = ReplayBuffer(storage=LazyTensorStorage(256), sampler=SamplerWithoutReplacement(), batch_size=64)
before = evaluate(ppo_actor.chunk_policy(), eval_env(), 50, progress=False)["success_rate"]
ppo_collector = Collector(train_env(), ppo_actor, frames_per_batch=256, total_frames=768,
                          auto_register_policy_transforms=False)  # fmt: skip
for batch in ppo_collector:  # [16 envs, 16 chunks]
    with torch.no_grad():
        gae(batch)  # "advantage", "value_target"
    minibatches.extend(batch.reshape(-1))
    for _ in range(8 * 256 // 64):  # 8 epochs of 4 minibatches
        out = ppo(minibatches.sample())
        (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        torch.nn.utils.clip_grad_norm_(ppo.parameters(), 1.0)
        optim.step()
        optim.zero_grad()
ppo_collector.shutdown()
after = evaluate(ppo_actor.chunk_policy(), eval_env(), 50, progress=False)["success_rate"]
print(f"stock PPO    {before:.2f} -> {after:.2f} @ 768")
assert after > before + 0.2, (before, after)
assert all(v.numel() == 1 and math.isfinite(v.item()) for v in out.detach().values()), out  # scalars
