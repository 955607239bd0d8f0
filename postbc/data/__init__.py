"""Demonstrations: collect from a policy, save/load memory-mapped, chunked replay buffers, normalization."""

from postbc.data.buffers import (
    DemoMixReplayBuffer,
    chunk_demos,
    chunk_transitions,
    demo_buffer,
    episode_ends,
    episode_ids,
    offline_to_online_buffer,
)
from postbc.data.chunks import flatten_chunk, flatten_pad_mask, unflatten_chunk
from postbc.data.demos import (
    DemoFileError,
    check_finite,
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
    "check_finite",
    "chunk_demos",
    "chunk_transitions",
    "collect_demos",
    "demo_buffer",
    "demo_summary",
    "episode_ends",
    "episode_ids",
    "episode_successes",
    "flatten_chunk",
    "flatten_pad_mask",
    "load_demos",
    "offline_to_online_buffer",
    "read_header",
    "save_demos",
    "select_episodes",
    "unflatten_chunk",
]
