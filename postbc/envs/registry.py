"""The names of the benchmark envs (no simulator import: listing names is free).

>>> from postbc.envs.registry import ENV_NAMES, available_envs
>>> "metaworld/push-v3" in ENV_NAMES and "toy/fork" in ENV_NAMES
True
>>> len(available_envs())
58
"""

from __future__ import annotations

# Meta-World v3 tasks, in metaworld 3.1.1's ``ALL_V3_ENVIRONMENTS`` order (tests check the two agree).
METAWORLD_TASKS: tuple[str, ...] = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3",
    "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3", "drawer-open-v3",
    "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3", "handle-press-v3",
    "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "pick-place-wall-v3", "pick-out-of-hole-v3",
    "pick-place-v3", "plate-slide-v3", "plate-slide-side-v3", "plate-slide-back-v3",
    "plate-slide-back-side-v3", "peg-insert-side-v3", "peg-unplug-side-v3", "soccer-v3", "stick-push-v3",
    "stick-pull-v3", "push-v3", "push-wall-v3", "push-back-v3", "reach-v3", "reach-wall-v3",
    "shelf-place-v3", "sweep-into-v3", "sweep-v3", "window-open-v3", "window-close-v3",
)  # fmt: skip
METAWORLD_PREFIX = "metaworld/"
TOY_FORK = "toy/fork"
ROBOSUITE_PREFIX = "robosuite/"
ROBOSUITE_TASKS: tuple[str, ...] = ("lift", "can", "square")  # robomimic's Lift, Can, Square (robosuite Lift,
# PickPlaceCan, NutAssemblySquare)

ROBOTICS_PREFIX = "robotics/"
ROBOTICS_TASKS: tuple[str, ...] = ("fetch-push", "fetch-pick-place", "pointmaze-fork")  # gymnasium-robotics'
# FetchPush-v4, FetchPickAndPlace-v4 and PointMaze on a two-route "fork" map
POINTMAZE_FORK = ROBOTICS_PREFIX + "pointmaze-fork"
PUSHT = "pusht/push-t"  # gym-pusht's PushT-v0 with state observations

ENV_NAMES: tuple[str, ...] = (
    TOY_FORK,
    *(METAWORLD_PREFIX + t for t in METAWORLD_TASKS),
    *(ROBOSUITE_PREFIX + t for t in ROBOSUITE_TASKS),
    *(ROBOTICS_PREFIX + t for t in ROBOTICS_TASKS),
    PUSHT,
)


def available_envs() -> list[str]:
    """Every name :func:`postbc.envs.make_env` accepts."""
    return list(ENV_NAMES)


def check_env_name(name: str) -> str:
    """Return ``name`` if it is a known env, else raise a ValueError listing the known names.

    >>> check_env_name("toy/fork")
    'toy/fork'
    """
    if name not in ENV_NAMES:
        raise ValueError(f"unknown env {name!r}; known envs: {list(ENV_NAMES)}")
    return name
