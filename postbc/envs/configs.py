"""Initial configurations as data: integer config ids, disjoint split pools and the reset schedule.

An episode starts from an *initial configuration* (object and goal positions in Meta-World, the start
point on ``toy/fork``). Each configuration is a deterministic function of one integer id, so a data
set or an evaluation can name exactly which configurations it used. The three splits live in disjoint
integer ranges, so they cannot share a configuration by construction:

==========  ===========================
split       ids
==========  ===========================
"demo"      ``[0, 10**6)``
"finetune"  ``[10**6, 2 * 10**6)``
"eval"      ``[2 * 10**6, 3 * 10**6)``
(none)      ``[3 * 10**6, 2**31)``: ``make_env(configs=None)`` draws here
==========  ===========================

>>> from postbc.envs.configs import config_pool, ConfigSchedule
>>> config_pool("toy/fork", "eval", 3)
[2000000, 2000001, 2000002]
>>> sched = ConfigSchedule([5, 6, 7], seed=0)
>>> sorted(sched.next() for _ in range(3))
[5, 6, 7]
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SPLITS: tuple[str, ...] = ("demo", "finetune", "eval")
SPLIT_SIZE = 10**6
_FREE_LOW, _FREE_HIGH = len(SPLITS) * SPLIT_SIZE, 2**31


def split_range(split: str) -> range:
    """The integer range of config ids that belongs to ``split``.

    >>> split_range("finetune")
    range(1000000, 2000000)
    """
    if split not in SPLITS:
        raise ValueError(f"unknown config split {split!r}; known splits: {list(SPLITS)}")
    start = SPLITS.index(split) * SPLIT_SIZE
    return range(start, start + SPLIT_SIZE)


def config_pool(name: str, split: str, n: int) -> list[int]:
    """``n`` config ids of ``split`` for the env ``name`` (the first ``n`` ids of the split's range).

    The pools of different splits are disjoint for every ``n``; the same ``(split, n)`` always gives the
    same ids. ``name`` is validated and kept in the signature so that a task could later get its own
    pools; today all envs share the ranges of :func:`split_range`.

    Args:
        name: an env name of :data:`postbc.envs.ENV_NAMES`.
        split: "demo", "finetune" or "eval".
        n: pool size, ``0 <= n <= 10**6``.

    >>> config_pool("metaworld/push-v3", "demo", 2)
    [0, 1]
    """
    from postbc.envs.registry import check_env_name

    check_env_name(name)
    if not 0 <= n <= SPLIT_SIZE:
        raise ValueError(f"config_pool: n={n} must lie in [0, {SPLIT_SIZE}]")
    return list(split_range(split)[:n])


def split_of(config_id: int) -> str | None:
    """The split a config id belongs to, ``None`` for ids outside the named splits.

    >>> split_of(2000005), split_of(5), split_of(3000000)
    ('eval', 'demo', None)
    """
    for split in SPLITS:
        if config_id in split_range(split):
            return split
    return None


class ConfigSchedule:
    """Which config id the next reset starts from.

    With a pool (a list of ids or a split name plus ``pool_size``) the ids are visited in a random
    order drawn from ``seed``; after the whole pool has been used the order is reshuffled and the pool
    cycles. With ``configs=None`` each reset draws a fresh id from ``[3 * 10**6, 2**31)``, outside every
    named split, so ad-hoc rollouts never touch the demo/finetune/eval pools.

    Args:
        configs: ``None``, a split name ("demo", "finetune", "eval") or a sequence of ints.
        seed: seed of the visiting order.
        pool_size: number of ids taken from a split when ``configs`` is a split name.

    >>> s = ConfigSchedule("eval", seed=1, pool_size=2)
    >>> sorted({s.next() for _ in range(4)})
    [2000000, 2000001]
    >>> ConfigSchedule(None, seed=0).next() >= 3_000_000
    True
    """

    def __init__(self, configs: str | Sequence[int] | None, *, seed: int = 0, pool_size: int = 100):
        self._rng = np.random.default_rng(seed)
        if configs is None:
            self.pool: np.ndarray | None = None
        else:
            if isinstance(configs, str):
                ids = list(split_range(configs)[:pool_size])
            else:
                ids = [int(i) for i in configs]
            if not ids:
                raise ValueError("ConfigSchedule: the config pool is empty")
            if min(ids) < 0:
                raise ValueError(f"ConfigSchedule: config ids must be >= 0, got {min(ids)}")
            self.pool = np.asarray(ids, dtype=np.int64)
        self._order: np.ndarray = np.empty(0, dtype=np.int64)
        self._pos = 0

    def next(self) -> int:
        """The config id of the next episode."""
        if self.pool is None:
            return int(self._rng.integers(_FREE_LOW, _FREE_HIGH))
        if self._pos >= len(self._order):
            self._order = self._rng.permutation(self.pool)
            self._pos = 0
        out = int(self._order[self._pos])
        self._pos += 1
        return out
