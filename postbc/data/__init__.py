"""Demonstrations: collect from a policy, save/load memory-mapped, chunked replay buffers, normalization."""

from postbc.data.chunks import flatten_chunk, flatten_pad_mask, unflatten_chunk
from postbc.data.normalizer import Normalizer

__all__ = ["Normalizer", "flatten_chunk", "flatten_pad_mask", "unflatten_chunk"]
