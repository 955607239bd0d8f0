"""Q-ranked Best-of-N's builders: the IQL critic (:func:`best_of_n_loss`) and the actor that ranks with it.

The loop that trains them is :func:`postbc.train.finetune_best_of_n`; the DSRL and DPPO builders are
:mod:`postbc.losses.dsrl` and :mod:`postbc.losses.dppo`.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import IQLLoss

from postbc import keys
from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble

__all__ = ["best_of_n_loss", "make_best_of_n"]


def make_best_of_n(
    policy,
    qvalue,
    value,
    num_samples: int,
    *,
    num_qvalue_nets: int = 2,
    expectile: float = 0.7,
    aggregate: str = "min",
    action_steps: int | None = None,
    critic_observation_key: NestedKey = keys.OBSERVATION,
    bootstrap_truncated: bool = True,
) -> tuple[BestOfNActor, IQLLoss]:
    """The TorchRL pieces of Q-ranked Best-of-N: ``(actor, loss)`` for :func:`~postbc.train.finetune_best_of_n`.

    ``loss`` is TorchRL's ``IQLLoss`` over ``num_qvalue_nets`` heads built from the ``qvalue`` template
    (``Q(critic observation, flat executed chunk)``) and ``value`` (``V(critic observation)``); ``actor``
    ranks ``num_samples`` chunks of the frozen ``policy`` by ``aggregate`` over those very heads
    (:class:`~postbc.modules.best_of_n.LossQEnsemble`). No policy parameter enters the loss: its
    actor slot holds a parameter-free stand-in that declares the critic's observation key, because
    ``IQLLoss.qvalue_loss`` keeps only its actor's in_keys (plus "next" and the action) of a batch, so
    a critic reading another key than the policy would otherwise receive nothing.

    Example:
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1, num_inference_steps=2)
        >>> q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
        >>> v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
        >>> actor, loss = make_best_of_n(policy, q, v, 8, action_steps=1)
        >>> actor.num_samples, tuple(loss.qvalue_network_params.batch_size)
        (8, (2,))
        >>> sum(p.numel() for p in loss.actor_network_params.values(True, True))  # no policy weights in the loss
        0
    """
    loss = best_of_n_loss(qvalue, value, num_qvalue_nets=num_qvalue_nets, expectile=expectile,
                          critic_observation_key=critic_observation_key,
                          bootstrap_truncated=bootstrap_truncated)  # fmt: skip
    actor = BestOfNActor(policy, LossQEnsemble(loss, aggregate=aggregate), num_samples, action_steps=action_steps,
                         critic_observation_key=critic_observation_key)  # fmt: skip
    return actor, loss


def best_of_n_loss(qvalue, value, *, num_qvalue_nets: int = 2, expectile: float = 0.7,
                   critic_observation_key: NestedKey = keys.OBSERVATION,
                   bootstrap_truncated: bool = True) -> IQLLoss:  # fmt: skip
    """The critic half of :func:`make_best_of_n`: ``IQLLoss`` with a parameter-free stand-in actor.

    ``bootstrap_truncated=False`` makes a time-limit cut end the TD target (the loss reads ``"done"`` as its
    terminal flag), as :func:`~postbc.losses.dsrl.make_dsrl_sac` does; give the critic the time then.
    """
    stand_in = TensorDictModule(nn.Identity(), in_keys=[critic_observation_key], out_keys=["_iql_actor_unused"])
    loss = IQLLoss(stand_in, qvalue, value, num_qvalue_nets=num_qvalue_nets, expectile=expectile)
    if not bootstrap_truncated:
        loss.set_keys(terminated=keys.DONE)
    return loss
