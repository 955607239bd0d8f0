"""GBC policies as TensorDict modules, their plain ``nn.Module`` backbones and noise schedules.

Every policy follows one contract (``docs/design.md``, contract 1):
``Policy(obs_dim, action_dim, *, horizon=1, normalizer=None, ...)`` reads "observation" (and "noise"
for the families with ``supports_noise``) and writes an "action" chunk ``[*B, H, A]`` in env units;
``sample(td, N)`` gives ``[N, *B, H, A]``. :func:`as_actor` turns a policy into an actor of a base env
(one action ``[*B, A]`` per step) for ``env.rollout`` and TorchRL collectors.
"""

from postbc._moved import moved_names
from postbc.modules.backbones import DenoisingMLP, ResidualMLP
from postbc.modules.base import GBCPolicy
from postbc.modules.best_of_n import BestOfNActor, RankedNoiseActor
from postbc.modules.bet import BeTPolicy
from postbc.modules.chunk_queue import ChunkQueueActor, FirstActionActor, as_actor
from postbc.modules.diffusion import DiffusionPolicy
from postbc.modules.dppo import ChunkPolicy, DiffusionChainActor
from postbc.modules.flow import FlowPolicy
from postbc.modules.kmeans import kmeans  # noqa: F401  (not exported: postbc.modules.kmeans stays the function)
from postbc.modules.regression import GaussianRegressionPolicy, RegressionPolicy
from postbc.modules.schedules import DiffusionSchedule
from postbc.modules.sgac import SelfGuidedChunkActor
from postbc.modules.temporal_ensemble import TemporalEnsembleActor
from postbc.modules.tokens import TokenPolicy
from postbc.modules.transformer import CausalTransformer
from postbc.modules.world_model import (
    ChunkWorldModel,
    WorldModelOptActor,
    WorldModelScore,
    exploration_transitions,
    fit_world_model,
)

POLICY_FAMILIES = {
    "diffusion": DiffusionPolicy,
    "flow": FlowPolicy,
    "bet": BeTPolicy,
    "tokens": TokenPolicy,
    "regression": RegressionPolicy,
    "gaussian_regression": GaussianRegressionPolicy,
}
"""Name -> policy class; the families with ``supports_noise`` are the ones DSRL and DPPO can steer."""

__all__ = [
    "POLICY_FAMILIES",
    "BeTPolicy",
    "BestOfNActor",
    "CausalTransformer",
    "ChunkQueueActor",
    "ChunkWorldModel",
    "ChunkPolicy",
    "DenoisingMLP",
    "DiffusionChainActor",
    "DiffusionPolicy",
    "DiffusionSchedule",
    "FirstActionActor",
    "FlowPolicy",
    "GBCPolicy",
    "GaussianRegressionPolicy",
    "RankedNoiseActor",
    "RegressionPolicy",
    "ResidualMLP",
    "SelfGuidedChunkActor",
    "TemporalEnsembleActor",
    "TokenPolicy",
    "WorldModelOptActor",
    "WorldModelScore",
    "as_actor",
    "exploration_transitions",
    "fit_world_model",
]

# helpers this package exported before; still importable from here, with a DeprecationWarning
__getattr__ = moved_names(
    __name__,
    {
        "ChainDistribution": "postbc.modules.dppo",
        "SinusoidalTimeEmbedding": "postbc.modules.backbones",
        "squaredcos_cap_v2_betas": "postbc.modules.schedules",
    },
)
