"""The named random streams of a run: each one's seed is the run seed plus the stream's offset.

Example:
    >>> stream_seed("finetune_env", 2), stream_seed("pass_at_k", 2)
    (1002, 20002)
"""

from __future__ import annotations

SEED_STREAMS = {"finetune_env": 1_000, "eval": 10_000, "pass_at_k": 20_000, "obs_noise": 40_000,
                "exploration": 50_000}  # offsets from a seed


def stream_seed(stream: str, seed: int) -> int:
    """The seed of a run's named random stream: the run seed plus the stream's offset in :data:`SEED_STREAMS`.

    Streams never overlap for run seeds below 1000, so the finetuning envs, the held-out evaluation and the
    pass@k rollouts of one run draw independent configurations and noise.

    Example:
        >>> stream_seed("eval", 3)
        10003
    """
    if stream not in SEED_STREAMS:
        raise KeyError(f"stream_seed: unknown stream {stream!r}; one of {sorted(SEED_STREAMS)}")
    return SEED_STREAMS[stream] + int(seed)
