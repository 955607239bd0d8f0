"""PostBC on your robomimic, LeRobot or Minari data.

Demonstrations usually arrive as files: robomimic HDF5 (the Robomimic PH / MH data), LeRobot datasets
(parquet + metadata) or Minari datasets (the successor of D4RL). ``postbc.data.formats`` reads each into
postbc demos and writes postbc demos into each. Here 6 demos of Meta-World's scripted reach expert stand
in for your data: they are written in all three formats, read back bit for bit, and the robomimic file's
"train" demos pretrain a PostBC diffusion policy that is then evaluated on held-out configurations.
"""

import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import StepCounter

from postbc.data import Normalizer, chunk_demos, collect_demos
from postbc.data.formats import read_demos, robomimic_observation_keys, write_lerobot, write_minari, write_robomimic
from postbc.envs import make_env, make_expert
from postbc.evaluate import evaluate
from postbc.losses import DiffusionLoss
from postbc.modules import DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import pretrain
from postbc.transforms import PosteriorNoise

torch.manual_seed(0)
H, TASK = 4, "metaworld/reach-v3"
root = Path(tempfile.mkdtemp())


def env_for(split: str, seed: int):
    env = make_env(TASK, seed=seed, configs=split)  # Meta-World configurations: "demo", "finetune", "eval" pools
    env.append_transform(StepCounter(max_steps=100, step_count_key="episode_steps"))
    return env


# 1. Some demos (your files would come from elsewhere): 6 successful episodes of the noisy scripted expert.
demos = collect_demos(env_for("demo", 0), make_expert(TASK, noise_std=0.1, seed=0), 6, only_success=True,
                      progress=False)  # fmt: skip
print(f"{demos.shape[0]} transitions in {int(demos['episode'].max()) + 1} episodes, "
      f"observation {demos['observation'].shape[-1]}, action {demos['action'].shape[-1]}")

# 2. Write them in each format. robomimic keeps one dataset per observation key: name the 39 columns.
columns = {"robot0_eef_pos": 3, "robot0_gripper_qpos": 1, "object": 32, "goal": 3}
space = make_env(TASK, seed=0, configs="demo").action_spec.space
files = {
    "robomimic": write_robomimic(demos, root / "reach.hdf5", observation_keys=columns,
                                 env_args={"env_name": TASK}, filter_keys={"train": [0, 1, 2, 3, 4], "valid": [5]}),
    "lerobot": write_lerobot(demos, root / "reach_lerobot", fps=80, codebase_version="v3.0", task="reach the goal"),
    "minari": write_minari(demos, "metaworld/reach-expert-v0", root=root / "minari",
                           action_space=gym.spaces.Box(space.low.numpy(), space.high.numpy(), dtype=np.float32)),
}
print("robomimic obs keys:", robomimic_observation_keys(files["robomimic"]))

# 3. Read each back (the format is told from the file or folder). The demo keys come back bit for bit:
#    observation, action, ("next", observation / reward / done / terminated / truncated / success), episode, step_count.
options = {"robomimic": {"observation_keys": list(columns)}, "lerobot": {}, "minari": {}}
for name, path in files.items():
    back = read_demos(path, **options[name])
    same = [key for key in back.keys(True, True) if torch.equal(back.get(key), demos.get(key))]
    assert len(same) == len(list(back.keys(True, True))) == 13, (name, sorted(back.keys(True, True)))
    print(f"{name:9s} {str(path.relative_to(root)):34s} {back.shape[0]} rows, {len(same)} keys equal")

# 4. PostBC from the robomimic file's "train" demos (its mask/train filter key): the posterior ensemble,
#    posterior-noised chunk targets in a stock TorchRL buffer, a diffusion policy on them.
train = read_demos(files["robomimic"], observation_keys=list(columns), filter_key="train")
normalizer = Normalizer.fit(train, action_spec=make_env(TASK, seed=0, configs="demo").action_spec)
ensemble = PosteriorEnsemble(39, H * 4, num_members=8, normalizer=normalizer, hidden_sizes=(64, 64))
ensemble.fit(train, horizon=H, steps=200, batch_size=256, lr=1e-3, seed=0, progress=False)
rows = chunk_demos(ensemble.annotate(train, horizon=H), horizon=H)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(rows.shape[0]), batch_size=128,
                                transform=PosteriorNoise(alpha=1.0, normalizer=normalizer, seed=0))  # fmt: skip
buffer.extend(rows)
policy = DiffusionPolicy(39, 4, horizon=H, normalizer=normalizer, width=128, num_blocks=2, num_inference_steps=8)
loss = DiffusionLoss(policy)
loss.set_keys(action="action_target")  # PostBC: the loss reads the noised targets
stats = pretrain(loss, buffer, steps=300, lr=1e-3, progress=False)

# 5. Evaluate on held-out configurations of the env the demos came from.
result = evaluate(policy, env_for("eval", 1), 5, seed=1, progress=False)
print(f"PostBC from reach.hdf5 (5 train demos, 300 steps): held-out success {result['success_rate']:.2f} "
      f"on {result['num_episodes']} episodes, loss {stats['loss_diffusion']:.3f}")
assert result["num_episodes"] == 5 and np.isfinite(stats["loss_diffusion"])
