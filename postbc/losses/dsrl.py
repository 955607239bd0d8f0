"""DSRL losses: noise-space SAC on a frozen diffusion/flow policy, and DSRL-NA (noise aliasing).

Both run on the noise-action env of :class:`~postbc.transforms.noise_to_action.NoiseToAction`
(Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space RL"): the action ``w``
is the frozen policy's initial noise in ``[-b, b]^{H A}``, decoded deterministically into the
executed chunk ``a = pi_dp(s, w)_{0:h}``.

* **DSRL-SAC** is stock TorchRL :class:`~torchrl.objectives.SACLoss` on that env (no new loss):
  :func:`make_dsrl_sac` builds the TanhNormal noise actor, LayerNorm + Tanh MLP critics
  ``Q(s, w)`` and the loss, with a TD(0) discount ``gamma^h`` per chunk decision.
* **DSRL-NA** (:class:`DSRLNALoss`) uses that many noises alias the same action. An action-space
  critic ensemble ``Q^A_j(s, a)`` (``j = 1..K``, ``K = 2``) is TD-trained on the executed chunks,

  .. math::

      y = R + \\gamma^{h'} (1 - \\text{term}) \\min_j \\bar Q^A_j\\big(s', \\pi_{dp}(s', w')_{0:h}\\big),
      \\quad w' \\sim \\pi_W(\\cdot | s'),

      \\mathcal{L}_{Q^A} = \\sum_j \\mathbb{E}\\,(Q^A_j(s, a) - y)^2,

  with ``R`` the chunk's discounted reward sum, ``h'`` its executed length (``("next",
  "executed_steps")``) and ``bar Q^A`` a Polyak-averaged target (``SoftUpdate``). A noise-space
  critic ``Q^W(s, w)`` is distilled from it on fresh noise ``w ~ N(0, I)`` (clipped to the box),

  .. math::

      \\mathcal{L}_{Q^W} = \\mathbb{E}_{w \\sim N(0, I)}\\big(Q^W(s, w) - \\operatorname{agg}_j
      Q^A_j(s, \\pi_{dp}(s, w)_{0:h})\\big)^2,

      \\operatorname{agg} = \\min \\text{ or mean (no gradient through it)},

  so ``Q^W`` learns from every noise, not only the ones the agent tried. The actor ``pi_W`` (a
  TanhNormal over the noise box) maximizes ``Q^W`` with a SAC temperature whose target entropy is 0:

  .. math::

      \\mathcal{L}_\\pi = \\mathbb{E}\\big[\\alpha \\log \\pi_W(w|s) - Q^W(s, w)\\big],\\ w \\sim \\pi_W,

      \\mathcal{L}_\\alpha = -\\mathbb{E}\\big[\\log\\alpha\\,(\\log \\pi_W(w|s) + \\bar{\\mathcal H})\\big],
      \\ \\bar{\\mathcal H} = 0.

The action-space TD target carries no entropy bonus: ``Q^A`` values actions, and the noise entropy
lives in the noise space, where the actor's loss accounts for it.

This module builds the actors, critics and losses of both (:func:`make_dsrl_sac`, :func:`make_dsrl_na`,
:func:`make_chunk_sac` for SAC from scratch on the chunk env, :func:`make_noise_actor`); the DSRL-NA loss
itself is in :mod:`postbc.losses.dsrl_na`, the networks' :class:`~postbc.modules.mlp.MLP` and its fused
evaluation in :mod:`postbc.modules.mlp` and ``find_transform`` in :mod:`postbc.transforms.utils` (their public
names import from here too).
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, ValueEstimators

from postbc import keys
from postbc.losses.dsrl_na import AGGREGATES, DSRLNALoss  # noqa: F401  (their home since the split; importable here)
from postbc.modules.mlp import MLP  # its home since the move; importable from here too
from postbc.transforms.execute_chunk import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction
from postbc.transforms.utils import find_transform  # its home since the move; importable from here too


# ------------------------------------------------------------------------------------ builders
def find_noise_to_action(env) -> NoiseToAction:
    """The :class:`NoiseToAction` transform of a transformed env (a ValueError if there is none).

    >>> from postbc.envs.bandit import ContextualBandit
    >>> find_noise_to_action(ContextualBandit())
    Traceback (most recent call last):
    ...
    ValueError: env has no NoiseToAction transform (transforms: None); append NoiseToAction(policy)
    """
    n2a = find_transform(env, NoiseToAction)
    if n2a is None:
        raise ValueError(
            f"env has no NoiseToAction transform (transforms: {getattr(env, 'transform', None)}); "
            "append NoiseToAction(policy)"
        )
    return n2a


def _obs_dim(env, observation_key: NestedKey) -> int:
    return int(env.observation_spec[observation_key].shape[-1])


def make_noise_actor(
    env,
    *,
    hidden: int = 256,
    num_layers: int = 3,
    observation_key: NestedKey = keys.OBSERVATION,
    action_key: NestedKey = keys.ACTION,
) -> ProbabilisticActor:
    """TanhNormal actor over the noise box of a :class:`NoiseToAction` env.

    ``s -> (loc, scale)`` by a LayerNorm + Tanh MLP; ``w = b tanh(u)``, ``u ~ N(loc, scale)`` (TorchRL's
    ``TanhNormal`` with ``low=-b, high=b``). Deterministic mode gives the tanh of the mean, ``b tanh(loc)``.
    The MLP's ``loc`` outputs start at zero, so the untrained actor is ``u ~ N(0, ~1)`` in every state and its
    deterministic action ``w = 0`` decodes to the pretrained policy's central chunk, not to a random
    state-dependent noise (measured on push-v3: that random start scored 0.10 against the policy's 0.35).
    Writes ``action_key`` (the noise), ``"loc"``, ``"scale"`` and ``"action_log_prob"``.

    >>> from torchrl.envs import TransformedEnv
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.modules.diffusion import DiffusionPolicy
    >>> from postbc.transforms.execute_chunk import ExecuteChunk
    >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
    >>> _ = env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)))
    >>> actor = make_noise_actor(env, hidden=16, num_layers=1)
    >>> actor(env.reset())["action"].shape
    torch.Size([6])
    """
    n2a = find_noise_to_action(env)
    b = n2a.action_bound  # b, or 1 on the unit box
    return _tanh_actor(env, -b, b, hidden=hidden, num_layers=num_layers, observation_key=observation_key,
                       action_key=action_key)  # fmt: skip


def _tanh_actor(
    env, low, high, *, hidden, num_layers, observation_key: NestedKey, action_key: NestedKey
) -> ProbabilisticActor:
    """``s -> (loc, scale)`` (LayerNorm + Tanh MLP) -> TanhNormal on ``[low, high]`` of the env's action."""
    spec = env.full_action_spec[action_key]
    mlp = MLP(_obs_dim(env, observation_key), 2 * int(spec.shape[-1]), hidden=hidden, num_layers=num_layers)
    dim = int(spec.shape[-1])
    with torch.no_grad():  # start at loc = 0 in every state (NormalParamExtractor: loc is the first half)
        mlp.net[-1].weight[:dim].zero_()
        mlp.net[-1].bias[:dim].zero_()
    net = nn.Sequential(mlp, NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4))
    module = TensorDictModule(net, in_keys=[observation_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
        default_interaction_type=ExplorationType.DETERMINISTIC,
    )


def dsrl_target_entropy(noise_dim: int, noise_bound: float) -> float:
    """DSRL's SAC target entropy (0 for a TanhNormal on ``[-1, 1]^D``) in TorchRL's ``[-b, b]`` units: ``D log b``.

    >>> round(dsrl_target_entropy(16, 1.5), 3)
    6.487
    """
    return float(noise_dim) * math.log(float(noise_bound))


def make_dsrl_sac(
    env,
    *,
    hidden: int = 256,
    num_layers: int = 3,
    gamma: float = 0.99,
    alpha_init: float = 0.02,
    target_entropy: float | str | None = None,
    max_alpha: float | None = None,
    loss_function: str = "l2",
    bootstrap_truncated: bool = True,
    observation_key: NestedKey = keys.OBSERVATION,
) -> tuple[ProbabilisticActor, ValueOperator, SACLoss]:
    """DSRL-SAC: stock ``SACLoss`` on a :class:`NoiseToAction` env. Returns ``(actor, qvalue, loss)``.

    The critic is ``Q(s, w)`` (LayerNorm + Tanh MLP, 2 copies inside ``SACLoss``); the TD(0) discount
    of one decision is ``gamma ** h`` (``h = NoiseToAction.action_steps``; exact except for a chunk cut
    short by a truncation, which the stock estimator cannot see). Pair it with ``SoftUpdate(loss, tau=...)``.

    The temperature defaults are chosen for a sparse ``success - 1`` reward:

    * ``target_entropy=None`` is DSRL's target 0 on the unit box (ajwagen/dsrl, ``target_ent: 0.0``),
      written in TorchRL's units: ``TanhNormal(low=-b, high=b)`` counts ``log b`` per dimension, so
      the target is :func:`dsrl_target_entropy` ``= H A log b`` (+6.5 nats for ``H A = 16``, ``b = 1.5``).
      On a ``NoiseToAction(..., unit_box=True)`` env the actor is a TanhNormal on ``[-1, 1]`` (DSRL's own
      units, the noise is ``b u``): the target is 0 and the soft value's bonus ``-alpha log pi`` carries no
      ``H A log b`` per decision (on ``[-b, b]`` that constant, ``alpha x 11.4`` nats for ``H A = 28``, is
      paid on every decision that goes on and lost at a success, so it favours episodes that do not end).
      SAC's usual ``"auto"`` (``-H A``) lets the noise actor collapse onto whatever a young critic overrates.
    * ``alpha_init=0.02`` keeps the entropy bonus per decision (``alpha * H[pi]``, about 0.4 at the
      initial ~19 nats) well below the reward of one decision (``-h``), so a chunk that ends in success is
      worth more than one that goes on from the first update. With DSRL's ``alpha_init=1`` and our
      ~20x fewer updates per env step the bonus (~+16 per decision) inverted that order for thousands
      of updates (measured on push-v3: Q of success-ending transitions -1.5 vs +45 for the others).
    * ``max_alpha`` (SACLoss's cap) keeps that order while the temperature rises to hold the target
      entropy: the bonus is at most ``max_alpha * H[pi]``.

    ``bootstrap_truncated=False`` makes a time-limit cut terminal in the TD target (the loss reads
    ``("next", "done")`` as its ``terminated`` key), as DSRL's code does. Give the actor and critic the
    time left (e.g. the recipe's ``time_feature``) so that this target stays Markov. With a discount of
    0.99 per decision and bootstrapped cuts, the critic's horizon (100 decisions) is 2.6x a 150-step
    episode's 38, and the per-decision biases of the max over noise compound over it: on push-v3 the
    critic's Q(s, w) ended at +8.7 against returns of -7.5, uncorrelated with them (Pearson -0.17).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from postbc.envs.bandit import ContextualBandit
        >>> from postbc.modules.diffusion import DiffusionPolicy
        >>> from postbc.transforms.execute_chunk import ExecuteChunk
        >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
        >>> _ = env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, width=16, num_blocks=1)))
        >>> actor, qvalue, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
        >>> sorted(k for k in loss(env.rollout(4, actor)).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
    """
    n2a = find_noise_to_action(env)
    actor = make_noise_actor(env, hidden=hidden, num_layers=num_layers, observation_key=observation_key)
    if target_entropy is None:
        target_entropy = dsrl_target_entropy(n2a.noise_dim, n2a.action_bound)  # 0 on the unit box
    sac = {"alpha_init": alpha_init, "max_alpha": max_alpha, "target_entropy": target_entropy,
           "loss_function": loss_function}
    return _sac_with_critic(env, actor, n2a.action_steps, hidden, num_layers, gamma, sac, observation_key,
                            bootstrap_truncated)


def _sac_with_critic(env, actor, action_steps, hidden, num_layers, gamma, sac_kwargs, observation_key: NestedKey,
                     bootstrap_truncated=True):
    """``(actor, Q(s, action), SACLoss)`` with 2 LayerNorm-Tanh critics and a ``gamma ** h`` TD(0) target.

    ``bootstrap_truncated=False`` points the loss's ``terminated`` key at ``done``: a time-limit cut then
    ends the TD target like a success does (DSRL's semantics).
    """
    spec = env.full_action_spec[keys.ACTION]
    qnet = MLP(_obs_dim(env, observation_key) + int(spec.shape[-1]), 1, hidden=hidden, num_layers=num_layers)
    qvalue = ValueOperator(qnet, in_keys=[observation_key, keys.ACTION], out_keys=["state_action_value"])
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, action_spec=spec, **sac_kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma**action_steps)
    if not bootstrap_truncated:
        loss.set_keys(terminated=keys.DONE)
    return actor, qvalue, loss


def make_chunk_sac(
    env,
    *,
    hidden: int = 256,
    num_layers: int = 3,
    gamma: float = 0.99,
    alpha_init: float = 0.02,
    target_entropy: float | str = "auto",
    max_alpha: float | None = None,
    loss_function: str = "l2",
    bootstrap_truncated: bool = True,
    observation_key: NestedKey = keys.OBSERVATION,
) -> tuple[ProbabilisticActor, ValueOperator, SACLoss]:
    """Stock SAC on a chunk env's own action box, no pretrained policy: the from-scratch baseline.

    The same actor and critic architecture as :func:`make_dsrl_sac`, but the action is the executed
    chunk itself (``[h * A]`` in the bounds :class:`~postbc.transforms.ExecuteChunk` declares), so the
    only difference from DSRL-SAC is the missing pretrained policy. The TD(0) discount per decision is
    ``gamma ** h``. Train it with :func:`~postbc.train.finetune_dsrl.finetune_dsrl`, which warms up
    with uniform actions on an env without :class:`NoiseToAction`. ``alpha_init`` is small for the
    reason :func:`make_dsrl_sac` gives; the target entropy is SAC's usual ``"auto"`` (``-h A``).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from postbc.envs.bandit import ContextualBandit
        >>> from postbc.transforms.execute_chunk import ExecuteChunk
        >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(2))
        >>> actor, qvalue, loss = make_chunk_sac(env, hidden=16, num_layers=1)
        >>> actor(env.reset())["action"].shape, round(float(loss.value_estimator.gamma), 4)
        (torch.Size([4]), 0.9801)
    """
    chunk = find_transform(env, ExecuteChunk)
    if chunk is None:
        transforms = getattr(env, "transform", None)
        raise ValueError(f"make_chunk_sac: env has no ExecuteChunk transform (transforms: {transforms})")
    if find_transform(env, NoiseToAction) is not None:
        raise ValueError("make_chunk_sac: env has a NoiseToAction transform; use make_dsrl_sac for DSRL-SAC")
    spec = env.full_action_spec[keys.ACTION]
    if not hasattr(spec, "space") or not hasattr(spec.space, "low"):
        raise ValueError(f"make_chunk_sac: the action spec must be bounded, got {type(spec).__name__}")
    actor = _tanh_actor(env, spec.space.low, spec.space.high, hidden=hidden, num_layers=num_layers,
                        observation_key=observation_key, action_key=keys.ACTION)  # fmt: skip
    sac = {"alpha_init": alpha_init, "max_alpha": max_alpha, "target_entropy": target_entropy,
           "loss_function": loss_function}
    return _sac_with_critic(env, actor, chunk.action_steps, hidden, num_layers, gamma, sac, observation_key,
                            bootstrap_truncated)


def make_dsrl_na(
    env,
    *,
    hidden: int = 256,
    num_layers: int = 3,
    gamma: float = 0.99,
    alpha_init: float = 0.02,
    target_entropy: float | None = None,
    distill: str = "min",
    bootstrap_truncated: bool = True,
    observation_key: NestedKey = keys.OBSERVATION,
    fused: bool = True,
    distill_cache: bool = False,
) -> tuple[ProbabilisticActor, ValueOperator, ValueOperator, DSRLNALoss]:
    """DSRL-NA on a :class:`NoiseToAction` env. Returns ``(actor, action_qvalue, noise_qvalue, loss)``.

    ``Q^A(s, a)`` reads ``[observation, executed_chunk]`` (``[h * A]``), ``Q^W(s, w)`` reads
    ``[observation, action]`` (``[H * A]``); both are LayerNorm + Tanh MLPs. The temperature defaults
    are :func:`make_dsrl_sac`'s (``target_entropy=None`` is DSRL's 0 on the unit box, ``H A log b`` here), and
    so is ``bootstrap_truncated``. The networks read ``observation_key``; the frozen policy always decodes
    from ``"observation"`` (the loss's ``policy_observation`` key). ``fused`` and ``distill_cache``: see
    :class:`DSRLNALoss` (``distill_cache`` changes the distillation's estimator; off by default).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from postbc.envs.bandit import ContextualBandit
        >>> from postbc.modules.diffusion import DiffusionPolicy
        >>> from postbc.transforms.execute_chunk import ExecuteChunk
        >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
        >>> _ = env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, width=16, num_blocks=1)))
        >>> actor, qa, qw, loss = make_dsrl_na(env, hidden=16, num_layers=1)
        >>> sorted(k for k in loss(env.rollout(4, actor)).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue_action', 'loss_qvalue_noise']
    """
    n2a = find_noise_to_action(env)
    if n2a.unit_box:
        raise ValueError("make_dsrl_na: the env's NoiseToAction has unit_box=True; DSRL-NA's noise critic and "
                         "distillation read the noise in [-b, b] (NoiseToAction(..., unit_box=False))")  # fmt: skip
    if target_entropy is None:
        target_entropy = dsrl_target_entropy(n2a.noise_dim, n2a.noise_bound)
    obs_dim = _obs_dim(env, observation_key)
    exec_dim = n2a.action_steps * n2a.policy.action_dim
    actor = make_noise_actor(env, hidden=hidden, num_layers=num_layers, observation_key=observation_key)
    qa = ValueOperator(
        MLP(obs_dim + exec_dim, 1, hidden=hidden, num_layers=num_layers),
        in_keys=[observation_key, n2a.executed_key],
        out_keys=["state_action_value"],
    )
    qw = ValueOperator(
        MLP(obs_dim + n2a.noise_dim, 1, hidden=hidden, num_layers=num_layers),
        in_keys=[observation_key, keys.ACTION],
        out_keys=["state_action_value"],
    )
    loss = DSRLNALoss(
        actor,
        qa,
        qw,
        n2a.policy,
        action_steps=n2a.action_steps,
        noise_bound=n2a.noise_bound,
        gamma=gamma,
        alpha_init=alpha_init,
        target_entropy=target_entropy,
        distill=distill,
        fused=fused,
        distill_cache=distill_cache,
    )
    if n2a.executed_key != keys.EXECUTED_CHUNK:
        loss.set_keys(executed_chunk=n2a.executed_key)
    if observation_key != keys.OBSERVATION:  # the networks read observation_key, the frozen policy "observation"
        loss.set_keys(observation=observation_key)
    if not bootstrap_truncated:
        loss.set_keys(terminated=keys.DONE)
    return actor, qa, qw, loss
