"""solved_within: batched, early-stopped coverage gives each configuration's first success exactly, and a
configuration that is done is stepped no more."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv
from torchrl.envs.utils import RandomPolicy

from postbc.evaluate import solved_within


class EpisodeIndexEnv(EnvBase):
    """Episodes of ``length`` steps; only episode number ``succeed_on`` (0-based) succeeds, at its last step.

    ``steps_taken`` counts every ``_step`` call, so a test can see which sub-envs the batch stepped.
    """

    def __init__(self, succeed_on: int | None, length: int = 3):
        super().__init__(batch_size=torch.Size([]))
        self.succeed_on, self.length = succeed_on, length
        self.observation_spec = Composite(observation=Unbounded(shape=(1,)),
                                          success=Unbounded(shape=(1,), dtype=torch.bool))  # fmt: skip
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t, self.episode, self.steps_taken = 0, -1, 0

    def _reset(self, tensordict=None):
        self.t, self.episode = 0, self.episode + 1
        f = torch.zeros(1, dtype=torch.bool)
        return TensorDict(observation=torch.zeros(1), success=f, done=f.clone(), terminated=f.clone())

    def _step(self, tensordict):
        self.t += 1
        self.steps_taken += 1
        end = self.t >= self.length
        success = end and self.episode == self.succeed_on
        return TensorDict(observation=torch.full((1,), float(self.t)), reward=torch.zeros(1),
                          success=torch.tensor([success]), done=torch.tensor([end]),
                          terminated=torch.tensor([end]))  # fmt: skip

    def _set_seed(self, seed):
        return seed


def test_first_success_per_configuration_and_done_configurations_are_not_stepped():
    plan = [0, 2, None, 5, 1]  # config i succeeds first on episode plan[i]; None: never
    envs = [EpisodeIndexEnv(s) for s in plan]
    env = SerialEnv(len(plan), [lambda e=e: e for e in envs])
    out = solved_within(RandomPolicy(env.action_spec), env, 4, progress=False)
    assert out["first_success"] == [0, 2, None, None, 1]  # episode 5 is past the 4 tries
    assert out["episodes"] == [1, 3, 4, 4, 2]
    assert out["solved_within"] == {1: 0.2, 2: 0.4, 4: 0.6} and out["ceiling"] == 0.6
    # each sub-env ran exactly its own episodes: 3 steps each, nothing after it was done
    workers = env._envs
    assert [w.steps_taken for w in workers] == [3 * e for e in out["episodes"]]
    assert out["steps"] == 3 * max(out["episodes"])


def test_tries_not_a_power_of_two_is_reported_and_bad_arguments_are_refused():
    env = SerialEnv(2, [lambda: EpisodeIndexEnv(4), lambda: EpisodeIndexEnv(None)])
    out = solved_within(RandomPolicy(env.action_spec), env, 5, progress=False)
    assert out["first_success"] == [4, None] and list(out["solved_within"]) == [1, 2, 4, 5]
    assert out["solved_within"][4] == 0.0 and out["solved_within"][5] == 0.5
    with pytest.raises(ValueError, match="tries"):
        solved_within(RandomPolicy(env.action_spec), env, 0, progress=False)
    with pytest.raises(ValueError, match="batched along one dim"):
        one = EpisodeIndexEnv(0)
        solved_within(RandomPolicy(one.action_spec), one, 2, progress=False)
