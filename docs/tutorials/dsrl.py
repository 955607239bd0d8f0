"""DSRL: steer a frozen diffusion policy by learning, with TorchRL's SACLoss, which initial noise to feed it.

The env is wrapped so that its action is the policy's initial noise ``w`` (``NoiseToAction`` decodes it
into the chunk the policy would produce from it, under ``no_grad``); a stock SAC actor and critic then
learn in that noise space, and the diffusion weights never change. ``make_dsrl_sac`` builds the actor,
the critic and TorchRL's ``SACLoss`` with DSRL's temperature settings; ``finetune_dsrl`` warms up on the
pretrained policy's own noise ``w ~ N(0, I)``, then trains and evaluates on held-out contexts.
"""

import math

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from postbc.data import demo_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.losses import DiffusionLoss
from postbc.losses.dsrl import make_dsrl_sac
from postbc.modules import DiffusionPolicy
from postbc.train import FinetuneSchedule, finetune_dsrl, pretrain
from postbc.transforms import ExecuteChunk, NoiseToAction

torch.manual_seed(0)
RADIUS = 0.25

# 1. A weak policy: 85% of the demos at the mirror image of the rewarding disc, 15% inside it.
demos = ContextualBandit(radius=RADIUS).weak_demos(400, good_fraction=0.15, noise=0.1)  # one step per episode
policy = DiffusionPolicy(2, 2, horizon=1, width=64, num_blocks=1)
buffer = demo_buffer(demos, batch_size=128, seed=0)
pretrain(DiffusionLoss(policy), buffer, steps=800, lr=2e-3, ema=False, progress=False)


# 2. The noise env: base env -> ExecuteChunk (a chunk per step) -> NoiseToAction (the action is w).
def noise_env(configs, seed):
    env = TransformedEnv(ContextualBandit(radius=RADIUS, max_steps=1, configs=configs, seed=seed), ExecuteChunk(1))
    return env.append_transform(NoiseToAction(policy, noise_bound=1.5))


env, eval_env = noise_env(range(1000, 2000), 0), noise_env(range(10_000, 10_200), 1)
print("action spec (the noise box):", tuple(env.action_spec.shape), float(env.action_spec.space.high[0]))
check_env_specs(env)  # the noise env's specs match what it returns

# 3. DSRL-SAC: TorchRL's SACLoss over the noise; gamma 0 because every episode is one decision.
actor, qvalue, loss = make_dsrl_sac(env, hidden=64, num_layers=2, gamma=0.0, target_entropy=0.0, alpha_init=0.1)
# The schedule (budget, evaluation points, checkpoints) is one object that every finetuner takes.
schedule = FinetuneSchedule(total_steps=250, eval_every=250, eval_episodes=50, eval_seed=12345, progress=False)
out = finetune_dsrl(env, eval_env, actor, loss, schedule, warmup_steps=50, utd_ratio=0.5, batch_size=128,
                    frames_per_batch=16, lr=1e-3)  # fmt: skip
print("DSRL-SAC    ", " -> ".join(f"{p['success_rate']:.2f} @ {p['env_steps']}" for p in out["curve"]))
assert out["curve"][-1]["success_rate"] > out["curve"][0]["success_rate"] + 0.2, out["curve"]
losses = {k: v for k, v in out["curve"][-1].items() if k.startswith("loss_")}
assert losses and all(math.isfinite(v) for v in losses.values()), losses
steps = env.rollout(8, actor, break_when_any_done=False)  # the trained actor's noise lies in the box
assert all(env.action_spec.is_in(a) for a in steps["action"]), "a noise action outside the spec"
