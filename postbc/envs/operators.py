"""Multi-human-like demonstrators for robomimic's Lift and Can: six scripted "operators" of three proficiencies.

robomimic's multi-human (MH) datasets come from six people, two "better", two "okay" and two "worse"
operators (robomimic's ``better`` / ``okay`` / ``worse`` filter keys), whose demonstrations differ in
speed, smoothness, pauses, grasp approach and how often a grasp is retried. The scripted experts of
:mod:`postbc.envs.robosuite` are one fast, precise operator; :data:`MH_OPERATORS` are six
parameter sets of the same controller that reproduce those differences:

==============  =======  ==============  =====  =========  =====  ==============
operator        quality  approach        speed  tolerance  noise  pauses
==============  =======  ==============  =====  =========  =====  ==============
better_top      better   vertical        1.0    1.5 cm     0.05   none
better_back     better   from the base   0.8    1.5 cm     0.05   none
okay_top        okay     vertical        0.6    2.0 cm     0.15   2% x 5 steps
okay_left       okay     from the left   0.6    2.0 cm     0.15   2% x 5 steps
okay_far_back   okay     8 cm from base  0.6    2.0 cm     0.15   2% x 5 steps
worse_top       worse    vertical        0.4    2.5 cm     0.3    5% x 8 steps
worse_front     worse    from the front  0.5    2.5 cm     0.3    3% x 8 steps
==============  =======  ==============  =====  =========  =====  ==============

Lift's six are :data:`MH_OPERATORS`; Can's (:data:`CAN_OPERATORS`) have ``okay_far_back`` in
``okay_left``'s place (:func:`mh_operators` gives a task's set). The approach is where the descent onto
the object starts (:class:`~postbc.envs.robosuite.Style`'s ``offset``): straight above it, or 5 cm
toward the robot's base (-x), to its left (+y) or away from the base (+x), so that the demos hold several
grasp approaches; a pause holds the arm still (the gripper keeps its command) for some steps, started
with a probability per step; a looser alignment tolerance closes off-center, misses more often, and
retries (robomimic's corrections).
:func:`collect_operator_demos` gathers demos from each, :func:`operator_filter_keys` gives robomimic's
filter keys for them, and :func:`approach_slopes` reads each demo's approach back from its actions.
Each operator's held-out success is measured in ``studies/robosuite_operators.py``.

>>> from tensordict import TensorDict
>>> expert = OperatorExpert("lift", MH_OPERATORS[2], seed=0)
>>> td = TensorDict({"observation": torch.zeros(4, 19), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
>>> expert(td)["action"].shape
torch.Size([4, 7])
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase

from postbc import keys
from postbc.envs.expert_base import IS_INIT
from postbc.envs.experts import RobosuiteExpert
from postbc.envs.robosuite import HOVER, OBJECT_POSITION, Style

OPERATOR = "operator"  # demo key: the operator index (in the operators' list) of every transition
QUALITIES = ("better", "okay", "worse")


@dataclass(frozen=True)
class Operator:
    """One demonstrator: a controller :class:`~postbc.envs.robosuite.Style`, action noise and pauses.

    Attributes:
        name: e.g. "okay_left".
        quality: "better", "okay" or "worse" (robomimic MH's operator groups).
        style: approach offset, speed and alignment tolerance.
        noise_std: Gaussian action noise std (before clipping to ``[-1, 1]``).
        pause_prob: probability per step of starting a pause.
        pause_steps: length of a pause in steps.
    """

    name: str
    quality: str
    style: Style = field(default_factory=Style)
    noise_std: float = 0.0
    pause_prob: float = 0.0
    pause_steps: int = 0

    def __post_init__(self):
        if self.quality not in QUALITIES:
            raise ValueError(f"Operator {self.name!r}: quality must be one of {QUALITIES}, got {self.quality!r}")
        if not 0 <= self.pause_prob < 1 or self.pause_steps < 0 or (self.pause_prob > 0) != (self.pause_steps > 0):
            raise ValueError(
                f"Operator {self.name!r}: pause_prob in [0, 1) and pause_steps >= 0, both zero or both set; "
                f"got pause_prob={self.pause_prob}, pause_steps={self.pause_steps}"
            )


MH_OPERATORS: tuple[Operator, ...] = (
    Operator("better_top", "better", Style(), noise_std=0.05),
    Operator("better_back", "better", Style(offset=(-0.05, 0.0), speed=0.8), noise_std=0.05),
    Operator("okay_top", "okay", Style(speed=0.6, tolerance=0.02), 0.15, 0.02, 5),
    Operator("okay_left", "okay", Style(offset=(0.0, 0.05), speed=0.6, tolerance=0.02), 0.15, 0.02, 5),
    Operator("worse_top", "worse", Style(speed=0.4, tolerance=0.025), 0.3, 0.05, 8),
    Operator("worse_front", "worse", Style(offset=(0.05, 0.0), speed=0.5, tolerance=0.025), 0.3, 0.03, 8),
)
# Can's okay_left would descend along the fingers' axis onto a can wider than the cube (6.6 cm against the
# fingers' 7.8 cm opening): its finger lands on the lid (held-out success 0.05 of 20). Can's second "okay"
# operator starts farther toward the base instead, a steeper diagonal than better_back's.
CAN_OPERATORS: tuple[Operator, ...] = tuple(
    Operator("okay_far_back", "okay", Style(offset=(-0.08, 0.0), speed=0.6, tolerance=0.02), 0.15, 0.02, 5)
    if op.name == "okay_left"
    else op
    for op in MH_OPERATORS
)


def mh_operators(task: str) -> tuple[Operator, ...]:
    """The six MH-like operators of ``task``: :data:`MH_OPERATORS`, on Can :data:`CAN_OPERATORS`.

    >>> [op.name for op in mh_operators("can")][3]
    'okay_far_back'
    """
    return CAN_OPERATORS if task == "can" else MH_OPERATORS


class OperatorExpert(RobosuiteExpert):
    """Lift's or Can's scripted expert as one :class:`Operator` demonstrates it, batched.

    The action is the styled expert's plus the operator's noise, clipped; during a pause the arm's six
    motion dims are 0 and the gripper keeps its noise-free command. Pauses are drawn from the
    expert's generator, so a rollout is a function of the env's seed and ``seed``; a row's pause ends
    where "is_init" is True (a new episode).

    Args:
        task: "lift" or "can".
        operator: the demonstrator.
        seed: seed of the noise and pause generator.

    Keys: reads "observation" ``[*B, D]`` (and "is_init" ``[*B, 1]`` when present); writes "action" ``[*B, 7]``.
    """

    def __init__(self, task: str, operator: Operator, *, seed: int = 0):
        super().__init__(task, noise_std=operator.noise_std, seed=seed, style=operator.style)
        self.operator = operator
        self.in_keys = [keys.OBSERVATION, IS_INIT]
        self.paused: torch.Tensor | None = None  # (*B,) steps of pause left

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        clean = self.clean_action(td)  # (*B, 7)
        action = self.add_noise(clean)
        op, batch = self.operator, clean.shape[:-1]
        if op.pause_steps == 0:
            return td.set(keys.ACTION, action)
        if self.paused is None or self.paused.shape != batch:
            self.paused = torch.zeros(batch, dtype=torch.long)
        if td.get(IS_INIT, None) is not None:
            self.paused = torch.where(td.get(IS_INIT).reshape(batch), 0, self.paused)
        start = torch.rand(batch, generator=self.generator) < op.pause_prob
        self.paused = torch.where((self.paused == 0) & start, op.pause_steps, self.paused)
        hold = (self.paused > 0).unsqueeze(-1)  # (*B, 1)
        still = torch.cat([torch.zeros_like(clean[..., :6]), clean[..., 6:]], -1)  # (*B, 7)
        self.paused = (self.paused - 1).clamp_min(0)
        return td.set(keys.ACTION, torch.where(hold, still, action))


def collect_operator_demos(
    env,
    task: str,
    per_operator: int,
    *,
    operators=None,
    seed: int = 0,
    max_attempts: int | None = None,
    progress: bool = True,
) -> TensorDict:
    """``per_operator`` successful episodes from each operator, in operator order, as one demo TensorDict.

    Operator ``i``'s expert is seeded ``seed + i``. Episode ids run 0.. across operators; the "operator"
    key ``[N]`` holds each transition's operator index in ``operators``.

    Args:
        env: the task's env (batch size ``[]``), e.g. ``make_env("robosuite/lift", configs="demo")``.
        task: "lift" or "can".
        per_operator: successful episodes per operator.
        operators: the demonstrators (default: :func:`mh_operators` of ``task``).
        seed: base seed of the operators' generators (the env's own seed is set once, by the caller).
        max_attempts: episodes an operator may try (default 10x ``per_operator``); a worse operator that
            succeeds 1 time in 10 needs more.
        progress: show a tqdm bar per operator.
    """
    from postbc.data import collect_demos  # postbc.data imports postbc.envs

    operators = mh_operators(task) if operators is None else operators
    parts, offset = [], 0
    for i, op in enumerate(operators):
        demos = collect_demos(env, OperatorExpert(task, op, seed=seed + i), per_operator, only_success=True,
                              max_attempts=max_attempts, progress=progress)  # fmt: skip
        demos[keys.EPISODE] = demos[keys.EPISODE] + offset
        demos[OPERATOR] = torch.full(demos.shape, i, dtype=torch.long)
        offset = int(demos[keys.EPISODE].max()) + 1
        parts.append(demos)
    return torch.cat(parts)


def episode_operators(demos: TensorDictBase) -> torch.Tensor:
    """``[E]``: the operator index of each episode id ``0..E-1`` of operator demos (-1 for an id no row has).

    >>> demos = TensorDict({"episode": torch.tensor([0, 0, 1, 3]), "operator": torch.tensor([3, 3, 0, 5])}, [4])
    >>> episode_operators(demos).tolist()
    [3, 0, -1, 5]
    """
    episode = demos[keys.EPISODE].reshape(-1)
    return torch.full((int(episode.max()) + 1,), -1).scatter_(0, episode, demos[OPERATOR].reshape(-1).long())


def operator_filter_keys(demos: TensorDictBase, operators=MH_OPERATORS) -> dict[str, list[int]]:
    """robomimic-style filter keys of operator demos: each quality and each operator name -> its episode ids.

    >>> demos = TensorDict({"episode": torch.tensor([0, 0, 1, 2]), "operator": torch.tensor([0, 0, 2, 5])}, [4])
    >>> operator_filter_keys(demos)["better"], operator_filter_keys(demos)["worse_front"]
    ([0], [2])
    """
    ops = episode_operators(demos)  # (E,)
    by_op = {i: (ops == i).nonzero().reshape(-1).tolist() for i in range(len(operators))}
    out = {q: sorted(e for i, op in enumerate(operators) if op.quality == q for e in by_op[i]) for q in QUALITIES}
    out.update({op.name: by_op[i] for i, op in enumerate(operators)})
    return out


def approach_slopes(demos, task: str) -> torch.Tensor:
    """Each demo's approach: its mean (x, y) action per unit of downward action on the first descent, ``[E, 2]``.

    The descent is the rows before the gripper first closes where the eef is 0.5 cm to (hover - 1.5 cm) above
    the object, within 7 cm sideways of it, and moving down (the transit to the approach's start and the
    retries after a missed grasp are left out). A vertical approach reads near ``(0, 0)``; one started 5 cm
    toward -x reads near ``(+0.8, 0)``. NaN where a demo has no such row.

    >>> obs = torch.zeros(3, 19)
    >>> obs[:, 0:3] = torch.tensor([[-0.02, 0.0, 0.87], [-0.01, 0.0, 0.86], [0.0, 0.0, 0.85]])  # down to the cube
    >>> obs[:, 9:12] = torch.tensor([0.0, 0.0, 0.83])
    >>> act = torch.tensor([[0.5, 0.0, -0.6, 0, 0, 0, -1.0]]).repeat(3, 1)
    >>> td = TensorDict({"observation": obs, "action": act, "episode": torch.zeros(3, dtype=torch.long)}, [3])
    >>> [round(v, 3) for v in approach_slopes(td, "lift")[0].tolist()]
    [0.833, 0.0]
    """
    obs, act, ep = demos[keys.OBSERVATION], demos[keys.ACTION], demos[keys.EPISODE]
    rel = obs[:, 0:3] - obs[:, OBJECT_POSITION[task]]  # (N, 3) eef relative to the object
    below_hover = rel[:, 2] < HOVER[task] - 0.015  # the transit to the approach's start is left out
    descent = (rel[:, 2] > 0.005) & below_hover & (rel[:, :2].norm(dim=-1) < 0.07) & (act[:, 2] < -0.1)
    out = []
    for e in torch.unique(ep):
        rows = (ep == e).nonzero().reshape(-1)
        closed = (act[rows, 6] > 0).nonzero()
        first = rows[: int(closed[0]) if len(closed) else len(rows)]  # the rows before the first close
        m = first[descent[first]]
        out.append(act[m, :2].sum(0) / -act[m, 2].sum() if len(m) else torch.full((2,), float("nan")))
    return torch.stack(out)  # (E, 2)


def mode_of(slope: torch.Tensor) -> str:
    """The approach a slope ``[2]`` reads as: vertical if under 0.5 sideways per unit down, else its direction."""
    if slope.norm() < 0.5:
        return "vertical"
    x, y = slope.tolist()
    return ("toward +x" if x > 0 else "toward -x") if abs(x) >= abs(y) else ("toward +y" if y > 0 else "toward -y")
