"""PostBC on your own data, in your own TorchRL replay buffer.

Any flat TensorDict of transitions works: here a stock TorchRL ``Collector`` records 20 episodes of a
noisy hand-written controller on Gymnasium's Pendulum into a stock ``TensorDictReplayBuffer``. postbc
adds the posterior noise to *your* buffer and trains a diffusion policy on it; nothing else changes.
"""

import math

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, InitTracker, SerialEnv, StepCounter, TransformedEnv
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from postbc.data import Normalizer, chunk_demos
from postbc.data.buffers import episode_ids
from postbc.losses import DiffusionLoss
from postbc.modules import ChunkQueueActor, DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import pretrain
from postbc.transforms import PosteriorNoise

torch.manual_seed(0)
H = 4  # actions per chunk

# 1. Your data: any collector, any buffer. Episodes are told apart by the collector's traj_ids.
env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=50))
env.set_seed(0)


def controller(observation):  # a noisy PD controller on the pole angle: the "expert"
    cos, sin, velocity = observation.unbind(-1)
    torque = -(6.0 * torch.atan2(sin, cos) + 1.0 * velocity) + 0.3 * torch.randn_like(velocity)
    return torque.clamp(-2.0, 2.0).unsqueeze(-1)


expert = TensorDictModule(controller, in_keys=["observation"], out_keys=["action"])
user_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=128)
for batch in Collector(env, expert, frames_per_batch=500, total_frames=1000, auto_register_policy_transforms=False):
    user_buffer.extend(batch)
data = user_buffer[:]  # a flat TensorDict [1000]: observation, action, ("next", ...), ("collector", "traj_ids")
print(f"{data.shape[0]} transitions in {episode_ids(data).unique().numel()} episodes")

# 2. The posterior: a bootstrap ensemble over the episodes, then one noise factor per row.
normalizer = Normalizer.fit(data, action_spec=env.action_spec)
ensemble = PosteriorEnsemble(3, H * 1, num_members=8, normalizer=normalizer, hidden_sizes=(64, 64))
ensemble.fit(data, horizon=H, steps=200, batch_size=256, lr=1e-3, seed=0, progress=False)
annotated = ensemble.annotate(data, horizon=H)  # adds "action_chol" / "action_deviations" per row

# 3. Chunk the rows and put them in a stock buffer with the PostBC transform on it.
rows = chunk_demos(annotated, horizon=H)  # "action" [N, H, A], "action_is_pad" [N, H], every chunk start kept
episode, full = episode_ids(rows), ~rows["action_is_pad"].any(-1)  # full: a chunk of H real actions
source = episode_ids(annotated)
for e in source.unique():  # an episode of L transitions keeps all L - H + 1 full chunk starts (and L rows)
    length = int((source == e).sum())
    assert int((episode == e).sum()) == length and int(full[episode == e].sum()) == length - H + 1, int(e)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(rows.shape[0]), batch_size=128,
                                transform=PosteriorNoise(alpha=1.0, normalizer=normalizer, seed=0))
buffer.extend(rows)
sample = buffer.sample()
spread = (sample["action_target"] - sample["action"]).std().item()
print(f"posterior noise on the targets: std {spread:.3f} (env units)")
assert spread > 0.05, "the targets carry no posterior noise"  # measured: 0.16

# 4. Pretrain a diffusion policy on the noised targets: PostBC is this one key remap.
policy = DiffusionPolicy(3, 1, horizon=H, normalizer=normalizer, width=64, num_blocks=2, num_inference_steps=8)
loss = DiffusionLoss(policy)
loss.set_keys(action="action_target")
stats = pretrain(loss, buffer, steps=200, lr=1e-3, progress=False)
print(f"pretraining loss after 200 steps: {stats['loss_diffusion']:.3f}")
assert math.isfinite(stats["loss_diffusion"])

# 5. Run it in a plain (batched) TorchRL env: TorchRL's MultiStepActorWrapper serves the chunk one action
#    per step and replans every 2 actions (InitTracker tells it where episodes start).
run_env = TransformedEnv(SerialEnv(2, lambda: GymEnv("Pendulum-v1")), InitTracker())
run_env.set_seed(1)
actor = MultiStepActorWrapper(policy, n_steps=H, replan_interval=2, action_keys=["action"])
rollout = run_env.rollout(50, actor, break_when_any_done=False)
print(f"rollout {tuple(rollout.batch_size)}, action {tuple(rollout['action'].shape)}, "
      f"mean reward {rollout['next', 'reward'].mean().item():.2f}")
assert rollout["action"].shape == (2, 50, 1)
assert all(run_env.action_spec.is_in(rollout["action"][:, t]) for t in range(50)), "an action outside the spec"

# 6. The same queue on a single, unbatched env (a bare GymEnv, batch_size []): TorchRL's wrapper needs a
#    batch dimension, postbc's ChunkQueueActor (that wrapper, extended) runs the step as a batch of one.
single_env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
single_env.set_seed(2)
single = single_env.rollout(20, ChunkQueueActor(policy, n_steps=H, replan_interval=2, action_keys=["action"]))
assert single["action"].shape == (20, 1)
assert all(single_env.action_spec.is_in(a) for a in single["action"]), "an action outside the spec"
