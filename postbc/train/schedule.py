"""What the finetuning driver runs, shared by every finetuner: :class:`FinetuneSchedule`.

One frozen dataclass holds the budget, the evaluation points, the checkpoints and the progress of a run;
:func:`~postbc.train.driver.run_finetuning` and every finetuning wrapper (``finetune_dsrl``,
``finetune_dppo``, ``finetune_best_of_n``, ``finetune_filtered_bc``) take it as ``schedule=``. Its
defaults are the only ones: a wrapper never re-declares them.

    >>> s = FinetuneSchedule(total_steps=1000, eval_points=4, eval_episodes=10)
    >>> s.eval_interval, s.eval_episodes, s.eval_seed, s.checkpoint_interval
    (250, 10, 0, 250)
    >>> FinetuneSchedule(total_steps=1000, eval_every=0)
    Traceback (most recent call last):
        ...
    ValueError: FinetuneSchedule.eval_every: need an integer >= 1 or None, got 0
"""

from __future__ import annotations

import dataclasses
import numbers
import os
import warnings
from dataclasses import dataclass
from typing import Any

__all__ = ["FinetuneSchedule", "resolve_schedule"]


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


@dataclass(frozen=True)
class FinetuneSchedule:
    """The schedule of a finetuning run (see :func:`~postbc.train.driver.run_finetuning` for how each is used).

    Attributes:
        total_steps: the budget in base-env steps (the sum of ``("next", "executed_steps")``; warm-up, base
            rounds and critic pre-fit data included). The last batch may overshoot it by less than one batch.
        eval_every: evaluate after the first batch reaching each multiple of this many env steps (and at 0 and
            at the end); ``None``: at 0 and at the end only (or every ``eval_points``-th of the budget).
        eval_points: the other way to say ``eval_every``: ``max(1, total_steps // eval_points)``. At most one
            of the two is set.
        eval_episodes: episodes per evaluation point.
        eval_seed: the seed of the eval env and of the evaluation's random draws, the same at every point.
        other_actor_episodes: at every point after the first, also evaluate the actor under the other
            exploration type on the first this many of the same episodes (0: not evaluated).
        log_every: env steps between two logs of the update statistics' window means.
        checkpoint: path of the run's checkpoint (``None``: none written, no resume).
        checkpoint_every: write the checkpoint after the collection that reaches each multiple of this many
            env steps (``None``: the evaluation interval; 1: after every collection).
        resume: continue from an existing ``checkpoint``.
        stop_after: return once this many env steps are collected (a preempted job); the same call again
            resumes. Ignored unless below ``total_steps``.
        progress: a tqdm bar over env steps.
    """

    total_steps: int
    eval_every: int | None = None
    eval_points: int | None = None
    eval_episodes: int = 20
    eval_seed: int = 0
    other_actor_episodes: int = 0
    log_every: int = 1000
    checkpoint: str | os.PathLike | None = None
    checkpoint_every: int | None = None
    resume: bool = True
    stop_after: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        def need(name: str, ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"FinetuneSchedule.{name}: need {what}, got {getattr(self, name)!r}")

        need("total_steps", _is_int(self.total_steps) and self.total_steps >= 1, "an integer >= 1")
        for name in ("eval_every", "eval_points", "checkpoint_every"):
            value = getattr(self, name)
            need(name, value is None or (_is_int(value) and value >= 1), "an integer >= 1 or None")
        if self.eval_every is not None and self.eval_points is not None:
            raise ValueError(f"FinetuneSchedule.eval_every and eval_points: set one of them, got "
                             f"eval_every={self.eval_every} and eval_points={self.eval_points}")  # fmt: skip
        need("eval_episodes", _is_int(self.eval_episodes) and self.eval_episodes >= 1, "an integer >= 1")
        need("eval_seed", _is_int(self.eval_seed), "an integer")
        need("other_actor_episodes", _is_int(self.other_actor_episodes) and self.other_actor_episodes >= 0,
             "an integer >= 0")  # fmt: skip
        need("log_every", _is_int(self.log_every) and self.log_every >= 1, "an integer >= 1")
        need("checkpoint", self.checkpoint is None or isinstance(self.checkpoint, (str, os.PathLike)),
             "a path or None")  # fmt: skip
        need("stop_after", self.stop_after is None or (_is_int(self.stop_after) and self.stop_after >= 0),
             "an integer >= 0 or None")  # fmt: skip
        need("resume", isinstance(self.resume, bool), "True or False")
        need("progress", isinstance(self.progress, bool), "True or False")

    @property
    def eval_interval(self) -> int | None:
        """Env steps between two evaluation points: ``eval_every``, or the budget over ``eval_points``, or None."""
        if self.eval_points is not None:
            return max(1, self.total_steps // self.eval_points)
        return self.eval_every

    @property
    def checkpoint_interval(self) -> int | None:
        """Env steps between two checkpoints: ``checkpoint_every``, else the evaluation interval."""
        return self.checkpoint_every if self.checkpoint_every is not None else self.eval_interval

    def replace(self, **changes: Any) -> FinetuneSchedule:
        """A copy with ``changes`` (checked again).

        >>> FinetuneSchedule(total_steps=100, eval_every=50).replace(stop_after=60).stop_after
        60
        """
        return dataclasses.replace(self, **changes)


_FIELDS = frozenset(f.name for f in dataclasses.fields(FinetuneSchedule))


def split_schedule_keywords(keywords: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(the schedule's fields among keywords, the others)``: a deprecated call form's keywords, apart.

    >>> split_schedule_keywords({"total_steps": 10, "lr": 1e-3})
    ({'total_steps': 10}, {'lr': 0.001})
    """
    return ({k: v for k, v in keywords.items() if k in _FIELDS},
            {k: v for k, v in keywords.items() if k not in _FIELDS})  # fmt: skip


def resolve_schedule(
    caller: str, schedule: FinetuneSchedule | None, keywords: dict[str, Any], *, stacklevel: int = 3
) -> FinetuneSchedule:
    """``schedule``, or (deprecated) the schedule the old keywords describe, with a ``DeprecationWarning``.

    ``keywords`` are the schedule's fields a caller passed as keyword arguments of ``caller`` (the form before
    :class:`FinetuneSchedule`); the fields left out take the schedule's defaults. ``stacklevel``: the warning's,
    3 for a ``caller`` its user calls directly (4 behind :func:`~postbc.train.call_forms.old_call_form`).

    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     s = resolve_schedule("finetune_x", None, {"total_steps": 10, "eval_every": 5})
    >>> s == FinetuneSchedule(total_steps=10, eval_every=5), "schedule=" in str(caught[0].message)
    (True, True)
    """
    unknown = sorted(set(keywords) - _FIELDS)
    if unknown:
        raise TypeError(f"{caller}() got unexpected keyword arguments {unknown}")
    if schedule is not None:
        if not isinstance(schedule, FinetuneSchedule):
            raise TypeError(f"{caller}: schedule= takes a FinetuneSchedule, got {type(schedule).__name__}")
        if keywords:
            raise TypeError(f"{caller}: got schedule= and the schedule's keywords {sorted(keywords)}; "
                            "put them in the schedule (schedule.replace(...))")  # fmt: skip
        return schedule
    if "total_steps" not in keywords:
        raise TypeError(f"{caller}: missing schedule= (a postbc.train.FinetuneSchedule)")
    warnings.warn(f"{caller}: the keywords {sorted(keywords)} are deprecated; pass "
                  f"schedule=FinetuneSchedule({', '.join(f'{k}=...' for k in sorted(keywords))}) instead",
                  DeprecationWarning, stacklevel=stacklevel)  # fmt: skip
    return FinetuneSchedule(**keywords)
