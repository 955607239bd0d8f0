"""The ladder's rung whose episodes end inside a chunk: DSRL must learn from cut chunks.

On :class:`tests.toy_envs.LateDiscBandit` (the disc pays from the second step on), chunks of 4 actions and a
4-step episode, a chunk that hits ends the episode at its second sub-step and one that misses runs whole:
every successful transition ends inside its chunk. The finetuning env scales the chunk reward by 0.1 after
:class:`~postbc.transforms.ExecuteChunk`, as the recipes do. A hit then pays 0.1 x (-1) and a miss
0.1 x (-4); a chunk env that loses the scale on cut chunks pays the hit -1, below the miss, and the critic
learns to miss (the defect this rung guards against: 0.02 -> 0.085 with it, 0.02 -> 0.605 without).
"""

from __future__ import annotations

import copy

import pytest
import torch
from torchrl.envs import RewardScaling

from postbc.data import demo_buffer
from postbc.losses.diffusion import DiffusionLoss
from postbc.losses.dsrl import make_dsrl_sac
from postbc.modules.diffusion import DiffusionPolicy
from postbc.train.finetune_dsrl import finetune_dsrl
from postbc.train.pretrain import pretrain
from postbc.train.schedule import FinetuneSchedule
from postbc.transforms import NoiseToAction, chunk_env
from tests.toy_envs import LateDiscBandit

RADIUS, H = 0.25, 4
EVAL_CONFIGS = list(range(10_000, 10_200))


def late_disc_env(policy, *, configs=None, seed=0, unit_box=False):
    bandit = LateDiscBandit(max_steps=H, radius=RADIUS, configs=configs, seed=seed)
    return chunk_env(bandit, H, gamma=0.99, transforms=[NoiseToAction(policy, noise_bound=1.5, unit_box=unit_box),
                                                         RewardScaling(loc=0.0, scale=0.1)])  # fmt: skip


def weak_chunk_demos(n=200, good_fraction=0.3):
    """Episodes of ``H`` steps in which a weak demonstrator holds its one action (30% aim at the disc)."""
    one_step = LateDiscBandit(radius=RADIUS).weak_demos(n, good_fraction=good_fraction,
                                                         generator=torch.Generator().manual_seed(0))  # fmt: skip
    return one_step[torch.arange(n).repeat_interleave(H)]  # (n * H,): each demo held for H steps


def test_the_env_pays_a_hit_that_ends_inside_the_chunk_more_than_a_miss():
    bandit = LateDiscBandit(max_steps=H, radius=RADIUS, seed=0)
    env = chunk_env(bandit, H, gamma=1.0, transforms=[RewardScaling(loc=0.0, scale=0.1)])
    hit = env.rollout(3, lambda td: td.set("action", bandit.target(td["observation"]).repeat(H)))
    miss = env.rollout(3, lambda td: td.set("action", (-bandit.target(td["observation"])).repeat(H)))
    assert hit["next", "executed_steps"].flatten().tolist() == [2] and hit["next", "success"].all()
    assert miss["next", "executed_steps"].flatten().tolist() == [4] and not miss["next", "success"].any()
    assert hit["next", "reward"].item() == torch.tensor(-0.1).item() > miss["next", "reward"].item()


@pytest.fixture(scope="module")
def weak_pretrained():
    """The weak diffusion policy (1500 BC steps on :func:`weak_chunk_demos`) and the global RNG state after it.

    Pretrained once for every loop seed and box: each run takes a copy and restores the RNG state, which is what
    pretraining afresh from ``torch.manual_seed(0)`` before every run would give, bit for bit.
    """
    torch.manual_seed(0)
    demos = weak_chunk_demos()
    policy = DiffusionPolicy(2, 2, horizon=H, width=64, num_blocks=1)
    pretrain(DiffusionLoss(policy), demo_buffer(demos, batch_size=128, horizon=H, seed=0), steps=1500, lr=1e-3,
             progress=False)  # fmt: skip
    return policy, torch.get_rng_state()


@pytest.mark.learning
@pytest.mark.parametrize("unit_box", [pytest.param(False, marks=pytest.mark.slow), True])
def test_dsrl_improves_a_weak_policy_whose_successes_end_inside_chunks(unit_box, weak_pretrained):
    """Weak pretrained policy (it hits the disc ~2% of the time), DSRL-SAC for 2400 env steps, loop seeds 0-2.

    Measured (one thread, final success over 200 eval episodes, loop seeds 0 / 1 / 2; the collector's env seeded
    before its first reset): on the [-b, b] box 0.29 / 0.445 / 0.175 (mean 0.30), on the unit box (the actor on
    [-1, 1], the noise 1.5 x its action; the recipe's DSRL-SAC) 0.82 / 0.19 / 0.915 (mean 0.64). One loop seed
    varies by more than the binomial sd (<= 0.035), so the rung averages three. With the transforms after the
    chunk skipped on cut chunks (the defect): 0.085 and 0.00 at loop seeds 0 and 1 (the earlier streams), so a
    mean of 0.2 separates the two by > 0.1 on either side. The [-b, b] box is marked ``slow`` (``pytest -m slow``):
    the recipes use the unit box, and each box costs about 100 s.
    """
    finals = []
    for loop_seed in (0, 1, 2):
        policy, rng = copy.deepcopy(weak_pretrained[0]), weak_pretrained[1]
        torch.set_rng_state(rng)
        env = late_disc_env(policy, seed=0, unit_box=unit_box)
        eval_env = late_disc_env(policy, configs=EVAL_CONFIGS, seed=1, unit_box=unit_box)
        actor, _, loss = make_dsrl_sac(env, hidden=64, num_layers=2, gamma=0.99, alpha_init=0.01,
                                       bootstrap_truncated=False)  # the recipes: a cut ends the TD target
        schedule = FinetuneSchedule(total_steps=2400, eval_episodes=200, eval_seed=12345, progress=False)
        out = finetune_dsrl(env, eval_env, actor, loss, schedule, warmup_steps=400, utd_ratio=0.5, batch_size=128,
                            frames_per_batch=16, lr=1e-3, seed=loop_seed)  # fmt: skip
        pretrained = out["curve"][0]["success_rate"]
        assert pretrained <= 0.3, pretrained
        finals.append(out["final"]["success_rate"])
    print(f"late-disc DSRL-SAC (unit box {unit_box}): pretrained ~0.02 -> finetuned {finals}")
    assert sum(finals) / 3 >= 0.2, finals
