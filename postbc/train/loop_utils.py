"""Pieces shared by the finetuning loops: env-step counting, evaluation points, logging, rates."""

from __future__ import annotations

import math

from tensordict import TensorDictBase

from postbc import keys
from postbc.evaluate import evaluate


def env_steps_of(batch: TensorDictBase, executed_key=(keys.NEXT, keys.EXECUTED_STEPS)) -> int:
    """Base-env steps in a batch of chunk transitions: ``sum(executed_steps)`` (1 per row without the key)."""
    executed = batch.get(executed_key, None)
    return int(batch.numel()) if executed is None else int(executed.sum())


def batch_success(batch: TensorDictBase) -> float | None:
    """Fraction of the episodes that ended in this batch which succeeded (``None``: no episode ended)."""
    nxt = batch.get(keys.NEXT)
    done = nxt.get(keys.DONE).reshape(-1)  # (N,)
    if not bool(done.any()) or keys.SUCCESS not in nxt.keys():
        return None
    return float(nxt.get(keys.SUCCESS).reshape(-1)[done].float().mean())


def run_evaluation(policy, env, num_episodes: int, *, seed: int, action_steps: int | None, env_steps: int) -> dict:
    """One point of the success curve: :func:`postbc.evaluate.evaluate` plus the env-step count."""
    result = evaluate(policy, env, num_episodes, seed=seed, action_steps=action_steps, progress=False)
    return {
        "env_steps": int(env_steps),
        "success_rate": result["success_rate"],
        "success_ci": tuple(result["success_ci"]),
        "mean_return": result["mean_return"],
        "num_episodes": num_episodes,
        "successes": [bool(x) for x in result["successes"]],  # per episode, for comparisons paired by config
        "config_ids": [int(c) for c in result["config_ids"]],
    }


def log_scalars(logger, scalars: dict[str, float], step: int) -> None:
    if logger is None:
        return
    for name, value in scalars.items():
        if value is not None:
            logger.log_scalar(name, float(value), step=step)


def per_second(count: float, elapsed: float) -> float:
    """``count / elapsed``, NaN when no time has passed.

    >>> per_second(10, 2.0), math.isnan(per_second(1, 0.0))
    (5.0, True)
    """
    return count / elapsed if elapsed > 0 else math.nan


def loop_summary(
    state: dict, count_key: str, *, elapsed: float, start_steps: int, start_updates: int, resumed_from, stopped: bool
) -> dict:
    """What an on-line finetuning loop returns: curve, counters, history, rates and resume info.

    ``count_key`` names the loop's own iteration counter ("rounds" for Best-of-N, "batches" for DPPO).

    >>> state = {"curve": [], "env_steps": 40, "rounds": 2, "updates": 10, "history": []}
    >>> out = loop_summary(state, "rounds", elapsed=2.0, start_steps=20, start_updates=0, resumed_from=20,
    ...                    stopped=False)
    >>> out["env_steps_per_s"], out["updates_per_s"], out["rounds"]
    (10.0, 5.0, 2)
    """
    return {
        "curve": state["curve"],
        "env_steps": state["env_steps"],
        count_key: state[count_key],
        "updates": state["updates"],
        "history": state["history"],
        "wall_time_s": elapsed,
        "env_steps_per_s": per_second(state["env_steps"] - start_steps, elapsed),
        "updates_per_s": per_second(state["updates"] - start_updates, elapsed),
        "resumed_from": resumed_from,
        "stopped": stopped,
    }
