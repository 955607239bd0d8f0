"""Finetune a weak pretrained diffusion policy with DPPO: PPO over its denoising chain, on TorchRL pieces.

The contextual bandit (``postbc.envs.bandit``) shows a context on the unit circle; an action that lands
in a small disc succeeds. The demonstrator hits the disc only 15% of the time and otherwise goes to the
opposite side, so the pretrained policy succeeds 1-5% of the time: a weak policy with the right mode in
its support, which is what finetuning needs. ``DiffusionChainActor`` exposes the denoising chain as a
per-step Gaussian policy (so TorchRL's ``ClipPPOLoss`` machinery applies, through its subclass
``DPPOLoss``); a stock TorchRL ``Collector`` runs it on an env with :class:`~postbc.transforms.ExecuteChunk`
(one env step executes a whole chunk), and the shared driver owns the env-step budget, evaluation and
checkpoints.
"""

import math

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, ValueOperator

from postbc.envs.bandit import ContextualBandit
from postbc.losses import DiffusionLoss
from postbc.losses.dppo import DPPOLoss
from postbc.modules import DiffusionPolicy
from postbc.modules.dppo import DiffusionChainActor
from postbc.train import pretrain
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
collector = Collector(train_env(), actor, frames_per_batch=256, total_frames=-1, auto_register_policy_transforms=False)
dppo = finetune_dppo(DPPOLoss(actor, critic, clip_epsilon=(0.1, 0.2)), collector, total_steps=768,
                     num_epochs=8, minibatch_size=64, actor_lr=1e-3, critic_lr=1e-3, gamma=0.9,
                     eval_env=eval_env(), eval_every=768, eval_episodes=50, progress=False)  # fmt: skip
print("DPPO        ", " -> ".join(f"{p['success_rate']:.2f} @ {p['env_steps']}" for p in dppo["curve"]))

# 3. What a wrong integration would fail: the lift, finite losses, chunks inside the env's action spec.
env = train_env()
check_env_specs(env)
assert dppo["curve"][-1]["success_rate"] > dppo["curve"][0]["success_rate"] + 0.2, dppo["curve"]
losses = {k: v for k, v in dppo["curve"][-1].items() if k.startswith("loss_")}
assert losses and all(math.isfinite(v) for v in losses.values()), losses
steps = env.rollout(2, actor, break_when_any_done=False)  # [16, 2]: the finetuned actor's chunks fit the spec
assert all(env.action_spec.is_in(steps["action"][:, t]) for t in range(2))
