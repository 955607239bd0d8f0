"""postbc.envs: names, specs, keys, configuration pools, and the toy/fork geometry."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from postbc import keys
from postbc.envs import ENV_NAMES, SPLITS, ConfigSchedule, available_envs, config_pool, make_env, split_of
from postbc.envs import fork as fk
from postbc.envs.registry import METAWORLD_TASKS

MW_SAMPLE = ["reach-v3", "push-v3", "drawer-open-v3"]


def test_unknown_name_lists_known_envs():
    with pytest.raises(ValueError, match="toy/fork") as err:
        make_env("metaworld/push-v2")
    assert "metaworld/push-v3" in str(err.value)
    with pytest.raises(ValueError, match="known envs"):
        config_pool("nope", "eval", 3)
    with pytest.raises(ValueError, match="known splits"):
        config_pool("toy/fork", "test", 3)
    assert available_envs() == list(ENV_NAMES) and len(ENV_NAMES) == 58  # fork, 50 MW, 3 robosuite, 3 robotics, push-t


def test_task_list_matches_metaworld():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert tuple(ALL_V3_ENVIRONMENTS) == METAWORLD_TASKS


def _check_keys(env, obs_dim: int, action_dim: int):
    obs_spec = env.observation_spec
    assert obs_spec[keys.OBSERVATION].dtype == torch.float32 and obs_spec[keys.OBSERVATION].shape == (obs_dim,)
    assert obs_spec[keys.CONFIG_ID].dtype == torch.int64 and obs_spec[keys.CONFIG_ID].shape == (1,)
    assert obs_spec[keys.SUCCESS].dtype == torch.bool and obs_spec[keys.SUCCESS].shape == (1,)
    assert keys.STEP_COUNT in obs_spec.keys() and "is_init" in obs_spec.keys()
    assert env.action_spec.shape == (action_dim,)
    assert (env.action_spec.space.low == -1).all() and (env.action_spec.space.high == 1).all()


def test_fork_specs_and_keys():
    env = make_env("toy/fork", configs="eval")
    check_env_specs(env, seed=0)
    _check_keys(env, 2, 2)
    # zero actions never reach the goal: truncated by StepCounter at MAX_STEPS
    zero = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 2), [keys.OBSERVATION], [keys.ACTION])
    td = env.rollout(200, zero)
    assert td.shape == (fk.MAX_STEPS,)
    assert td["next", keys.TRUNCATED][-1].item() and not td["next", keys.SUCCESS].any()
    assert td["next", keys.STEP_COUNT][-1].item() == fk.MAX_STEPS
    assert (td[keys.CONFIG_ID] == td[keys.CONFIG_ID][0]).all()
    assert split_of(int(td[keys.CONFIG_ID][0])) == "eval"


@pytest.mark.parametrize("task", MW_SAMPLE)
def test_metaworld_specs_and_keys(task):
    env = make_env(f"metaworld/{task}", configs="eval")
    check_env_specs(env, seed=0)
    _check_keys(env, 39, 4)
    td = env.rollout(5)
    assert td["next", keys.SUCCESS].dtype == torch.bool and td["next", keys.SUCCESS].shape == (5, 1)
    assert td[keys.CONFIG_ID].dtype == torch.int64
    assert env.transform[-2].max_steps == 500  # StepCounter at the task's max_path_length


@pytest.mark.parametrize("name", ["toy/fork", "metaworld/push-v3"])
def test_pools_disjoint_ids(name):
    pools = {s: set(config_pool(name, s, 5000)) for s in SPLITS}
    for a, b in itertools.combinations(SPLITS, 2):
        assert not pools[a] & pools[b], f"{a} and {b} share config ids"
    assert all(len(p) == 5000 for p in pools.values())
    assert config_pool(name, "eval", 7) == config_pool(name, "eval", 7)


def _initial_obs(env, ids):
    """Initial observation of each config id (the env cycles through a pool of exactly these ids)."""
    out = {}
    for _ in ids:
        td = env.reset()
        out[int(td[keys.CONFIG_ID])] = td[keys.OBSERVATION].clone()
    assert set(out) == set(ids)
    return out


def _min_cross_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    return torch.cdist(a.double(), b.double()).min().item()


def test_fork_pools_disjoint_positions():
    starts = {}
    for s in SPLITS:
        ids = config_pool("toy/fork", s, 300)
        starts[s] = torch.from_numpy(np.stack([fk.start_of(i) for i in ids]))  # (300, 2)
    for a, b in itertools.combinations(SPLITS, 2):
        assert _min_cross_distance(starts[a], starts[b]) > 0
    # the env really starts there
    ids = config_pool("toy/fork", "finetune", 5)
    obs = _initial_obs(make_env("toy/fork", configs=ids), ids)
    for i in ids:
        torch.testing.assert_close(obs[i], torch.from_numpy(fk.start_of(i)).float())


def test_metaworld_pools_disjoint_positions_and_reproducible():
    name = "metaworld/push-v3"
    ids = {s: config_pool(name, s, 12) for s in SPLITS}
    env = make_env(name, configs=sum(ids.values(), []), seed=1)
    obs = _initial_obs(env, sum(ids.values(), []))
    pos = {}
    for s in SPLITS:
        o = torch.stack([obs[i] for i in ids[s]])  # (12, 39)
        pos[s] = torch.cat([o[:, 4:7], o[:, 36:39]], -1)  # (12, 6) object and goal positions
    for a, b in itertools.combinations(SPLITS, 2):
        assert _min_cross_distance(pos[a], pos[b]) > 1e-3, f"{a} and {b} share an object/goal configuration"
    # the same id reproduces the same initial observation, in a fresh env with another seed
    i = ids["eval"][3]
    again = make_env(name, configs=[i], seed=7).reset()[keys.OBSERVATION]
    torch.testing.assert_close(obs[i], again, rtol=0, atol=0)
    assert (obs[i] - obs[ids["eval"][4]]).abs().max() > 1e-3


def test_same_config_same_obs_fork():
    a = make_env("toy/fork", configs=[42], seed=0).reset()[keys.OBSERVATION]
    b = make_env("toy/fork", configs=[42], seed=3).reset()[keys.OBSERVATION]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_schedule_cycles_in_seeded_order():
    ids = list(range(10))
    s1, s2, s3 = (ConfigSchedule(ids, seed=s) for s in (0, 0, 1))
    seq1 = [s1.next() for _ in range(20)]
    assert seq1 == [s2.next() for _ in range(20)]
    assert seq1 != [s3.next() for _ in range(20)]
    assert sorted(seq1[:10]) == ids and sorted(seq1[10:]) == ids
    env = make_env("toy/fork", configs=[3, 4, 5], seed=0)
    seen = [int(env.reset()[keys.CONFIG_ID]) for _ in range(6)]
    assert sorted(seen) == [3, 3, 4, 4, 5, 5]
    free = make_env("toy/fork", seed=0)
    assert split_of(int(free.reset()[keys.CONFIG_ID])) is None


class _AveragedExpert(torch.nn.Module):
    """Expert on the trunk; past the fork the mean of the left and right experts' actions."""

    def forward(self, obs):
        left = fk.expert_action(obs, torch.full(obs.shape[:-1], fk.LEFT))
        right = fk.expert_action(obs, torch.full(obs.shape[:-1], fk.RIGHT))
        return (left + right) / 2


def test_fork_averaged_action_collides():
    avg = fk.expert_action(torch.tensor([fk.FORK_STATE] * 2), torch.tensor([-1, 1])).mean(0)
    torch.testing.assert_close(avg, torch.tensor([0.0, 1.0]), atol=1e-4, rtol=0)
    env = make_env("toy/fork", configs="eval", seed=0)
    policy = TensorDictModule(_AveragedExpert(), [keys.OBSERVATION], [keys.ACTION])
    for _ in range(10):
        td = env.rollout(100, policy)
        assert td["next", "collision"][-1].item() and td["next", keys.TERMINATED][-1].item()
        assert not td["next", keys.SUCCESS].any()
        assert td[keys.OBSERVATION][-1, 1] >= fk.FORK_STATE[1] - 1e-4  # it got to the fork first


def test_fork_route_of():
    assert fk.route_of(torch.tensor([[0.0, -1.0], [0.3, 0.1], [0.4, 0.2]])) == fk.RIGHT
    assert fk.route_of(torch.tensor([[0.0, -1.0], [0.0, -0.5]])) == fk.NO_ROUTE
