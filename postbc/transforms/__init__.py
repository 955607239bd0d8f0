"""TorchRL transforms: chunk execution and DSRL's noise decoding (env side); target noise (replay-buffer side)."""

from postbc.transforms.execute_chunk import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise

__all__ = ["ExecuteChunk", "IsotropicNoise", "NoiseToAction", "PosteriorNoise"]
