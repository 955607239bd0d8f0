"""MH-like operators: the styled robosuite experts, pauses, the operator set's validation and filter keys (torch only).

The operators on the simulator (each solves held-out configurations, demos hold their approach) are in
tests/test_robosuite.py.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from postbc.envs.operators import MH_OPERATORS, OPERATOR, Operator, OperatorExpert, operator_filter_keys
from postbc.envs.robosuite import DEFAULT_STYLE, Style, can_action, lift_action


def lift_obs(eef, cube, gap=0.078):
    obs = torch.zeros(19)
    obs[0:3], obs[9:12] = torch.tensor(eef), torch.tensor(cube)
    obs[7:9] = torch.tensor([gap / 2, -gap / 2])
    return obs


def random_lift_obs(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 19, generator=g) * 0.05
    obs[:, 0:3] += torch.tensor([0.0, 0.0, 0.9])  # the gripper around the cube, within a few cm
    obs[:, 9:12] += torch.tensor([0.0, 0.0, 0.83])
    obs[:, 7] = torch.rand(n, generator=g) * 0.04  # fingers from closed to open
    obs[:, 8] = -obs[:, 7]
    return obs


def test_the_default_style_is_the_experts_own():
    obs = random_lift_obs(4096)
    assert torch.equal(lift_action(obs), lift_action(obs, DEFAULT_STYLE))
    assert torch.equal(lift_action(obs), lift_action(obs, Style(offset=(0.0, 0.0), speed=1.0, tolerance=0.015)))
    can = torch.zeros(64, 23)
    can[:, 16:19] = obs[:64, 9:12]
    can[:, :9] = obs[:64, :9]
    assert torch.equal(can_action(can), can_action(can, Style()))


def test_a_slower_style_caps_every_axis_and_keeps_the_direction():
    obs = random_lift_obs(2048)
    fast, slow = lift_action(obs), lift_action(obs, Style(speed=0.4))
    assert slow[:, :3].abs().max() <= 0.4 + 1e-6 and fast[:, :3].abs().max() > 0.9
    cos = torch.nn.functional.cosine_similarity(fast[:, :3], slow[:, :3], dim=-1)
    moving = fast[:, :3].norm(dim=-1) > 1e-3
    assert torch.allclose(cos[moving], torch.ones_like(cos[moving]), atol=1e-5)
    assert torch.equal(fast[:, 6], slow[:, 6])  # the gripper is not slowed


def test_an_offset_approach_goes_to_its_start_then_descends_along_the_diagonal():
    cube = (0.0, 0.0, 0.83)
    style = Style(offset=(-0.05, 0.0))
    high_above = lift_action(lift_obs((0.0, 0.0, 1.0), cube), style)  # over the cube but high: to the start
    assert high_above[0] < -0.4 and high_above[2] < -0.9
    at_start = lift_action(lift_obs((-0.05, 0.0, 0.89), cube), style)  # the start: along the line to the cube
    assert at_start[0] == pytest.approx(0.5, abs=1e-5) and at_start[2] == pytest.approx(-0.6, abs=1e-5)
    vertical = lift_action(lift_obs((-0.05, 0.0, 0.89), cube))  # the default style goes over the cube first
    assert vertical[0] == pytest.approx(0.5, abs=1e-5) and vertical[2] == pytest.approx(0.0, abs=1e-5)
    retry = lift_action(lift_obs((0.005, 0.0, 0.845), cube), style)  # low over the cube: straight down (retry)
    assert retry[2] < -0.1 and abs(float(retry[0])) < 0.1


def test_style_and_operator_reject_bad_parameters():
    with pytest.raises(ValueError, match="speed"):
        Style(speed=0.0)
    with pytest.raises(ValueError, match="tolerance"):
        Style(tolerance=0.2)
    with pytest.raises(ValueError, match="quality"):
        Operator("x", "great")
    with pytest.raises(ValueError, match="pause"):
        Operator("x", "okay", pause_prob=0.1, pause_steps=0)


def test_the_operator_set_mirrors_robomimic_mh():
    assert [op.quality for op in MH_OPERATORS] == ["better", "better", "okay", "okay", "worse", "worse"]
    assert len({op.name for op in MH_OPERATORS}) == 6
    assert len({op.style.offset for op in MH_OPERATORS}) >= 3  # several approaches
    noise = [op.noise_std for op in MH_OPERATORS]
    assert noise == sorted(noise)  # worse operators are noisier


def test_pauses_hold_the_arm_for_pause_steps_and_end_at_a_new_episode():
    op = Operator("p", "okay", Style(), noise_std=0.0, pause_prob=0.2, pause_steps=4)
    expert = OperatorExpert("lift", op, seed=0)
    obs = random_lift_obs(8)
    clean = lift_action(obs)
    held = []
    for t in range(200):
        td = TensorDict({"observation": obs, "is_init": torch.full((8, 1), t == 0)}, [8])
        action = expert(td)["action"]
        still = (action[:, :6] == 0).all(-1)
        assert torch.equal(action[:, 6], clean[:, 6])  # the gripper keeps its command
        assert torch.equal(action[~still], clean[~still])  # no noise: otherwise the expert's action
        held.append(still)
    held = torch.stack(held)  # (T, 8)
    moving = clean[:, :6].abs().sum(-1) > 0
    runs = []
    for row in held[:-4, moving].T:  # lengths of the pauses of each moving row, up to 4 steps before the end
        n = 0
        for h in row.tolist():
            if h:
                n += 1
            elif n:
                runs.append(n)
                n = 0
    assert len(runs) > 50 and all(r % 4 == 0 for r in runs)  # back-to-back pauses join
    share = held[:, moving].float().mean()
    assert 0.3 < share < 0.7  # p/(p + 1/4) = 0.44 of steps in a pause: started ~ every 5 steps, 4 long
    td = TensorDict({"observation": obs, "is_init": torch.ones(8, 1, dtype=torch.bool)}, [8])
    restarted = OperatorExpert("lift", Operator("q", "okay", pause_prob=1e-9, pause_steps=3), seed=0)
    restarted.paused = torch.full((8,), 3)
    assert torch.equal(restarted(td)["action"], clean)  # "is_init" ends a pause


def test_operator_filter_keys_group_episodes_by_quality_and_name():
    ops = torch.tensor([0, 0, 1, 2, 3, 4, 5, 5])
    demos = TensorDict({"episode": torch.tensor([0, 0, 1, 2, 3, 4, 5, 6]), OPERATOR: ops}, [8])
    keys = operator_filter_keys(demos)
    assert keys["better"] == [0, 1] and keys["okay"] == [2, 3] and keys["worse"] == [4, 5, 6]
    assert keys["worse_front"] == [5, 6] and keys["better_top"] == [0]
