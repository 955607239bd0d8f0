"""TorchRL transforms: chunk execution (env side) and posterior/isotropic target noise (replay-buffer side)."""

from postbc.transforms.execute_chunk import ExecuteChunk
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise

__all__ = ["ExecuteChunk", "IsotropicNoise", "PosteriorNoise"]
