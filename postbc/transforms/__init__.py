"""TorchRL transforms: chunk execution and DSRL's noise decoding (env side); target noise (replay-buffer side).

``ObservationNoise`` serves both sides (execution-time and training-time observation noise)."""

from postbc.transforms.execute_chunk import ExecuteChunk, chunk_env
from postbc.transforms.noise_to_action import NoiseToAction
from postbc.transforms.observation_noise import ObservationNoise, smoothing_pair
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise

__all__ = [
    "ExecuteChunk", "IsotropicNoise", "NoiseToAction", "ObservationNoise", "PosteriorNoise", "chunk_env",
    "smoothing_pair",
]
