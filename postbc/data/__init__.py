"""Demonstrations: collect from a policy, save/load memory-mapped, chunked replay buffers, normalization."""

from postbc._moved import moved_names
from postbc.data.buffers import (
    DemoMixReplayBuffer,
    chunk_demos,
    chunk_transitions,
    demo_buffer,
    offline_to_online_buffer,
)
from postbc.data.demos import (
    DemoFileError,
    collect_demos,
    demo_summary,
    episode_successes,
    load_demos,
    read_header,
    save_demos,
    select_episodes,
)
from postbc.data.normalizer import Normalizer

__all__ = [
    "DemoFileError",
    "DemoMixReplayBuffer",
    "Normalizer",
    "chunk_demos",
    "chunk_transitions",
    "collect_demos",
    "demo_buffer",
    "demo_summary",
    "episode_successes",
    "load_demos",
    "offline_to_online_buffer",
    "read_header",
    "save_demos",
    "select_episodes",
]

# helpers this package exported before; still importable from here, with a DeprecationWarning
__getattr__ = moved_names(
    __name__,
    {
        "check_finite": "postbc.data.demos",
        "episode_ends": "postbc.data.buffers",
        "episode_ids": "postbc.data.buffers",
        "flatten_chunk": "postbc.data.chunks",
        "flatten_pad_mask": "postbc.data.chunks",
        "unflatten_chunk": "postbc.data.chunks",
    },
)
