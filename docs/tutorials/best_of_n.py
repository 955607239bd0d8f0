"""Finetune a weak pretrained diffusion policy with Q-ranked Best-of-N, on TorchRL pieces.

The contextual bandit and the weak policy are those of the DPPO tutorial (``docs/tutorials/dppo.py``):
the demonstrator hits the rewarding disc 15% of the time, so the pretrained policy succeeds 1-5% of
the time with the right mode in its support. Best-of-N keeps the policy frozen: it samples N chunks and
executes the one that a learned critic (TorchRL's ``IQLLoss``, two Q heads) ranks highest.
``finetune_best_of_n(env, actor, loss, schedule, ...)`` runs it in a stock TorchRL ``Collector`` that it builds on
the env (one with :class:`~postbc.transforms.ExecuteChunk`); the critic's replay buffer, which holds the demos
too, is passed in; the shared driver owns the env-step budget, evaluation and checkpoints.
"""

import math

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, ValueOperator

from postbc.data import offline_to_online_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.losses import DiffusionLoss
from postbc.losses.best_of_n import make_best_of_n
from postbc.modules import DiffusionPolicy
from postbc.train import FinetuneSchedule, pretrain
from postbc.train.finetune_best_of_n import finetune_best_of_n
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

# 2. Best-of-N: sample N chunks from the frozen policy, execute the one two IQL Q heads rank highest
#    (their minimum). The critic (TorchRL's IQLLoss) learns from the collected chunks and from the demos,
#    labelled by the env's reward: a quarter of every batch (postbc's offline-to-online buffer).
success = demos["success"]  # (n, 1)
ones = torch.ones(n, 1, dtype=torch.long)
demo_steps = TensorDict({"observation": obs, "action": action, ("next", "observation"): obs,
                         ("next", "reward"): success.float() - 1, ("next", "done"): ones.bool(),
                         ("next", "terminated"): success, ("next", "executed_steps"): ones}, batch_size=[n])
replay = offline_to_online_buffer(demo_steps, online_capacity=4096, batch_size=256, offline_fraction=0.25)
q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[64, 64]), in_keys=["observation", "action"])
v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[64, 64]), in_keys=["observation"])
bon_actor, iql = make_best_of_n(policy, q, v, num_samples=16, action_steps=1)
schedule = FinetuneSchedule(total_steps=256, eval_episodes=50, progress=False)
bon = finetune_best_of_n(train_env(), bon_actor, iql, schedule, frames_per_batch=128, replay_buffer=replay,
                         utd_ratio=0.5, lr=1e-3, gamma=0.9, eval_env=eval_env())  # fmt: skip
print("Best-of-16  ", " -> ".join(f"{p['success_rate']:.2f} @ {p['env_steps']}" for p in bon["curve"]))

# 3. What a wrong integration would fail: the lift, finite losses, chunks inside the env's action spec.
env = train_env()
check_env_specs(env)
assert bon["curve"][-1]["success_rate"] > bon["curve"][0]["success_rate"] + 0.2, bon["curve"]
losses = {k: v for k, v in bon["curve"][-1].items() if k.startswith("loss_")}
assert losses and all(math.isfinite(v) for v in losses.values()), losses
steps = env.rollout(2, bon_actor, break_when_any_done=False)  # [16, 2]: the finetuned actor's chunks fit the spec
assert all(env.action_spec.is_in(steps["action"][:, t]) for t in range(2))
