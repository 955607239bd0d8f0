"""TorchRL transforms: chunk execution, DSRL's noise decoding and the sparse success reward (env side); target noise
(replay-buffer side).

``ObservationNoise`` serves both sides (execution-time and training-time observation noise)."""

from postbc.transforms.execute_chunk import ExecuteChunk, chunk_env
from postbc.transforms.noise_to_action import NoiseToAction
from postbc.transforms.observation_noise import ObservationNoise, smoothing_pair
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise
from postbc.transforms.sparse_reward import SparseSuccessReward

__all__ = [
    "ExecuteChunk", "IsotropicNoise", "NoiseToAction", "ObservationNoise", "PosteriorNoise", "SparseSuccessReward",
    "chunk_env", "smoothing_pair",
]
