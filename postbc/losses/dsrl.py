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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import LossModule, SACLoss, ValueEstimators
from torchrl.objectives.utils import _vmap_func, distance_loss

from postbc import keys
from postbc.modules.backbones import Linear, Mish, Tanh, linear
from postbc.modules.mlp import MLP  # its home since the move; importable from here too
from postbc.transforms.execute_chunk import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction, check_noise_policy, decode_executed
from postbc.transforms.utils import find_transform  # its home since the move; importable from here too

AGGREGATES = ("min", "mean")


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


# ------------------------------------------------------------------------------------ fused evaluation
_ELEMENTWISE = (nn.Tanh, Tanh, nn.Mish, Mish, nn.ReLU, nn.SiLU, nn.ELU, nn.GELU, nn.Identity)


def _mlp_plan(root: nn.Module, mlp: nn.Module, params: TensorDictBase) -> list | None:
    """How :func:`_mlp_apply` evaluates the :class:`MLP` ``mlp`` of the network ``root`` on ``params``, or None.

    One ``(kind, layer, weight key, bias key)`` per layer of ``mlp.net`` (``kind``: "linear", "norm" or
    "act"), the keys those of ``root``'s parameters in ``params`` (``TensorDict.from_module(root)``'s layout,
    what ``convert_to_functional`` stores). None if ``mlp`` is not an :class:`MLP` of Linear, affine
    LayerNorm and elementwise layers, or its parameters are not where its name says.
    """
    if not isinstance(mlp, MLP):
        return None
    prefix = next((tuple(n.split(".")) for n, m in root.named_modules() if m is mlp and n), None)
    if prefix is None:
        return None
    present = set(params.keys(include_nested=True, leaves_only=True))
    plan = []
    for i, layer in enumerate(mlp.net):
        if isinstance(layer, _ELEMENTWISE):
            plan.append(("act", layer, None, None))
            continue
        if isinstance(layer, nn.Linear) and layer.bias is not None:
            kind = "linear"
        elif isinstance(layer, nn.LayerNorm) and layer.elementwise_affine and layer.bias is not None:
            kind = "norm"
        else:
            return None
        wkey, bkey = (*prefix, "net", str(i), "weight"), (*prefix, "net", str(i), "bias")
        if wkey not in present or bkey not in present:
            return None
        plan.append((kind, layer, wkey, bkey))
    return plan


def _mlp_apply(plan: list, params: TensorDictBase, x: torch.Tensor, *, stacked: bool,
               detach: bool = False) -> torch.Tensor:  # fmt: skip
    """An :class:`MLP` evaluated on ``params`` as plain tensor code: ``x [*B, D] -> [*B, out]``.

    The layers' own functions (:func:`~postbc.modules.backbones.linear` for a
    :class:`~postbc.modules.backbones.Linear`, ``F.linear`` for an ``nn.Linear``, ``F.layer_norm``), on
    parameters read from ``params``. ``stacked``: ``params`` hold ``K`` copies along a leading dim
    (``convert_to_functional(expand_dim=K)``), each evaluated on the shared ``x``; the output is
    ``[K, *B, out]``, what ``vmap`` over the copies computes. ``detach``: the parameters enter detached.
    """
    heads = [[] for _ in range(params.batch_size[0] if stacked else 1)]
    for kind, _, wkey, bkey in plan:
        if kind == "act":
            for head in heads:
                head.append(None)
            continue
        w, b = params.get(wkey), params.get(bkey)
        if detach:
            w, b = w.detach(), b.detach()
        for head, pair in zip(heads, zip(w.unbind(0), b.unbind(0)) if stacked else [(w, b)]):
            head.append(pair)
    if not stacked:
        return _mlp_layers(plan, heads[0], x)
    return torch.stack([_mlp_layers(plan, head, x) for head in heads], 0)  # (K, *B, out)


def _mlp_layers(plan: list, weights: list, x: torch.Tensor) -> torch.Tensor:
    """Run the layers of ``plan`` with one ``(weight, bias)`` per parametrized layer (None for activations)."""
    h = x
    for (kind, layer, _, _), wb in zip(plan, weights):
        if kind == "act":
            h = layer(h)
        elif kind == "linear":
            h = linear(h, *wb) if isinstance(layer, Linear) else F.linear(h, *wb)
        else:
            h = F.layer_norm(h, layer.normalized_shape, wb[0], wb[1], layer.eps)
    return h


# ------------------------------------------------------------------------------------ DSRL-NA
class DSRLNALoss(LossModule):
    """DSRL with noise aliasing: action critics ``Q^A``, a distilled noise critic ``Q^W``, a noise actor.

    See the module docstring for the four objectives.

    Args:
        actor_network: a probabilistic actor (TanhNormal over ``[-b, b]^{H A}``) reading the observation
            and writing the noise under the ``action`` key (e.g. :func:`make_noise_actor`).
        action_qvalue_network: ``Q^A``, reads ``[observation, executed_chunk]`` and writes
            ``state_action_value`` ``[*B, 1]``; copied into an ensemble of ``num_qvalue_nets`` with
            independently re-drawn parameters, plus a target copy (update it with ``SoftUpdate``).
        noise_qvalue_network: ``Q^W``, reads ``[observation, action]`` and writes ``state_action_value``.
        policy: the frozen noise policy (``supports_noise``), the same one :class:`NoiseToAction` decodes.
        action_steps: ``h``, actions executed per decision.
        noise_bound: ``b`` (the distillation noise is clipped to it).
        num_qvalue_nets: size ``K`` of the ``Q^A`` ensemble (2).
        gamma: per-base-step discount; the bootstrap is discounted by ``gamma ** executed_steps``.
        alpha_init: the SAC temperature's initial value (default 1).
        fixed_alpha: keep the temperature at ``alpha_init`` (a buffer, not trained).
        target_entropy: the temperature's target entropy (default 0, as in DSRL-NA).
        distill: ``"min"`` or ``"mean"`` over the ensemble for the ``Q^W`` target.
        loss_function: ``"l2"`` (default), ``"smooth_l1"`` or ``"l1"``.
        fused: evaluate the actor and the critics as plain tensor code on their parameters when they are
            this module's :class:`MLP` s (each ``Q^A`` head on its slice of the stacked parameters, no
            ``vmap``, no TensorDict per call); the same values and gradients up to float rounding (the
            actor's bit for bit). Other architectures, or ``fused=False``, go through their modules.
        distill_cache: take the distillation pairs from the batch instead of drawing them: each row carries
            its own noise ``("distill_noise")`` and its decoded chunk ``("distill_chunk")``, written once by
            :meth:`distill_pairs` when the row enters the replay buffer (the frozen policy decodes a stored
            noise to the same chunk at every update). It halves the decoding of an update but changes the
            estimator: ``Q^W`` then sees one fixed noise per stored state instead of a fresh one per update
            (the same objective in expectation over the draws, far fewer distinct ``(s, w)`` pairs). Off by
            default; :class:`~postbc.train.finetune_dsrl.DSRLFinetuner` writes the pairs when it is on.

    Keys (``set_keys``): ``observation``, ``action`` (the noise), ``executed_chunk`` (read at
    ``("next", key)``, also ``Q^A``'s input key), ``executed_steps``, ``reward``, ``terminated`` (read
    at ``("next", key)``), ``state_action_value``, ``priority`` (written: ``td_error`` of ``Q^A``).

    Output: ``loss_qvalue_action``, ``loss_qvalue_noise``, ``loss_actor``, ``loss_alpha`` and the
    detached diagnostics ``alpha``, ``entropy``, ``q_action``, ``q_noise``, ``td_target``,
    ``distill_gap`` (mean ``|Q^W - target|``).

    Example:
        >>> from postbc.modules.diffusion import DiffusionPolicy
        >>> policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
        >>> net = nn.Sequential(nn.Linear(2, 8), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal,
        ...     distribution_kwargs={"low": -1.5, "high": 1.5}, return_log_prob=True)
        >>> qa = ValueOperator(MLP(4, 1, hidden=8, num_layers=1), in_keys=["observation", "executed_chunk"],
        ...                    out_keys=["state_action_value"])
        >>> qw = ValueOperator(MLP(6, 1, hidden=8, num_layers=1), in_keys=["observation", "action"])
        >>> loss = DSRLNALoss(actor, qa, qw, policy, action_steps=1)
        >>> B = 8
        >>> batch = TensorDict({"observation": torch.randn(B, 2), "action": torch.randn(B, 4).clamp(-1.5, 1.5),
        ...     "next": {"observation": torch.randn(B, 2), "executed_chunk": torch.rand(B, 2),
        ...              "reward": -torch.ones(B, 1), "terminated": torch.zeros(B, 1, dtype=torch.bool),
        ...              "executed_steps": torch.ones(B, 1, dtype=torch.int64)}}, batch_size=[B])
        >>> out = loss(batch)
        >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
        >>> out["loss_qvalue_action"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of :class:`DSRLNALoss` (change them with ``set_keys``).

        Attributes:
            observation: the state ``s`` the actor and critics read (root and ``("next", ...)``).
            policy_observation: the state the frozen policy decodes from (the policy's own "observation",
                also when the networks read a transformed one, e.g. normalized or with the time).
            action: the noise ``w`` the actor writes and the env took.
            executed_chunk: the executed chunk ``a`` ``[h * A]`` (read at ``("next", key)``; ``Q^A`` input).
            executed_steps: executed base steps ``h'`` (``("next", key)``), for ``gamma ** h'``.
            reward, terminated: read at ``("next", key)``.
            state_action_value: the critics' output key.
            priority: where the ``Q^A`` TD error is written.
            distill_noise, distill_chunk: a row's cached distillation noise ``[H * A]`` and its decoded
                executed chunk ``[h * A]`` (``distill_cache=True``; written by :meth:`distill_pairs`).
        """

        observation: NestedKey = keys.OBSERVATION
        policy_observation: NestedKey = keys.OBSERVATION
        action: NestedKey = keys.ACTION
        executed_chunk: NestedKey = keys.EXECUTED_CHUNK
        executed_steps: NestedKey = keys.EXECUTED_STEPS
        reward: NestedKey = keys.REWARD
        terminated: NestedKey = keys.TERMINATED
        state_action_value: NestedKey = "state_action_value"
        priority: NestedKey = "td_error"
        distill_noise: NestedKey = "distill_noise"
        distill_chunk: NestedKey = "distill_chunk"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: TensorDictModule
    action_qvalue_network: TensorDictModule
    noise_qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    action_qvalue_network_params: TensorDictParams
    noise_qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_action_qvalue_network_params: TensorDictParams
    target_noise_qvalue_network_params: TensorDictParams
    out_keys = [
        "loss_qvalue_action",
        "loss_qvalue_noise",
        "loss_actor",
        "loss_alpha",
        "alpha",
        "entropy",
        "q_action",
        "q_noise",
        "td_target",
        "distill_gap",
    ]

    def __init__(
        self,
        actor_network: ProbabilisticActor,
        action_qvalue_network: TensorDictModule,
        noise_qvalue_network: TensorDictModule,
        policy,
        *,
        action_steps: int,
        noise_bound: float = 1.5,
        num_qvalue_nets: int = 2,
        gamma: float = 0.99,
        alpha_init: float = 1.0,
        fixed_alpha: bool = False,
        target_entropy: float = 0.0,
        distill: str = "min",
        loss_function: str = "l2",
        fused: bool = True,
        distill_cache: bool = False,
    ) -> None:
        check_noise_policy(policy)
        if distill not in AGGREGATES:
            raise ValueError(f"distill must be one of {AGGREGATES}, got {distill!r}")
        if not 1 <= int(action_steps) <= policy.horizon:
            raise ValueError(f"action_steps must be in [1, H={policy.horizon}], got {action_steps}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if num_qvalue_nets < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}")
        self._in_keys = None
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(
            action_qvalue_network, "action_qvalue_network", num_qvalue_nets, create_target_params=True
        )
        self.convert_to_functional(noise_qvalue_network, "noise_qvalue_network")
        policy.requires_grad_(False)
        policy.eval()
        # the frozen decoder is kept out of the module tree: it is not trained, saved or moved with the loss
        self.__dict__["policy"] = policy
        self.action_steps, self.noise_bound = int(action_steps), float(noise_bound)
        self.num_qvalue_nets, self.gamma = int(num_qvalue_nets), float(gamma)
        self.distill, self.loss_function = distill, loss_function
        self.fixed_alpha = fixed_alpha
        log_alpha = torch.tensor(math.log(alpha_init))
        if fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.register_parameter("log_alpha", nn.Parameter(log_alpha))
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))
        self._vmap_qa = _vmap_func(self.action_qvalue_network, (None, 0), randomness=self.vmap_randomness)
        self.fused, self.distill_cache = bool(fused), bool(distill_cache)
        self._plans = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None
        self._plans = None  # the fused path checks the networks' keys against the loss's

    def _fused_plans(self) -> dict:
        """The fused evaluation of each network (``"qa"``, ``"qw"``, ``"actor"``), None where it falls back.

        A network is fused when it is an :class:`MLP` reading exactly the loss's keys, in the order its
        forward concatenates them; the actor when it is ``MLP -> NormalParamExtractor`` feeding the
        distribution of a ProbabilisticActor (``loc``, ``scale``), as :func:`make_noise_actor` builds it.
        """
        if self._plans is not None:
            return self._plans
        k = self.tensor_keys
        plans: dict = {"qa": None, "qw": None, "actor": None}
        if self.fused:
            for name, net, params, in_keys in (
                ("qa", self.action_qvalue_network, self.action_qvalue_network_params,
                 [k.observation, k.executed_chunk]),
                ("qw", self.noise_qvalue_network, self.noise_qvalue_network_params, [k.observation, k.action]),
            ):  # fmt: skip
                if list(net.in_keys) == in_keys and list(net.out_keys) == [k.state_action_value]:
                    plans[name] = _mlp_plan(net, getattr(net, "module", None), params)
            plans["actor"] = self._actor_plan()
        self._plans = plans
        return plans

    def _actor_plan(self):
        """``(MLP plan, NormalParamExtractor, probabilistic module)`` of a fusable actor, else None."""
        actor, k = self.actor_network, self.tensor_keys
        parts = list(getattr(actor, "module", []))
        if len(parts) != 2 or not isinstance(parts[0], TensorDictModule):
            return None
        params_module, prob = parts
        body = params_module.module
        if not (isinstance(body, nn.Sequential) and len(body) == 2 and isinstance(body[1], NormalParamExtractor)):
            return None
        dist_kwargs = getattr(prob, "distribution_kwargs", None)
        if (
            list(params_module.in_keys) != [k.observation]
            or list(params_module.out_keys) != ["loc", "scale"]
            or list(getattr(prob, "in_keys", [])) != ["loc", "scale"]
            or list(getattr(prob, "dist_keys", [])) != ["loc", "scale"]
            or not isinstance(dist_kwargs, dict)
            or getattr(prob, "safe", False)
        ):
            return None
        plan = _mlp_plan(actor, body[0], self.actor_network_params)
        return None if plan is None else (plan, body[1], prob)

    def make_value_estimator(self, value_type=None, **hyperparams):
        raise NotImplementedError("DSRLNALoss computes its own TD target (gamma ** executed_steps); set gamma=")

    @property
    def in_keys(self):
        if self._in_keys is None:
            k = self.tensor_keys
            nxt = keys.NEXT
            self._in_keys = [
                k.observation,
                *([k.policy_observation, (nxt, k.policy_observation)] if k.policy_observation != k.observation else []),
                k.action,
                (nxt, k.observation),
                (nxt, k.executed_chunk),
                (nxt, k.executed_steps),
                (nxt, k.reward),
                (nxt, k.terminated),
            ]
        return self._in_keys

    @property
    def _alpha(self) -> torch.Tensor:
        with torch.no_grad():
            return self.log_alpha.exp()

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"DSRLNALoss: the batch has no {key!r} entry (keys: {list(tensordict.keys(True))})")
        return value

    def _q_action(self, observation: torch.Tensor, chunk: torch.Tensor, params) -> torch.Tensor:
        """``Q^A_j(s, a)`` for every ensemble member: ``[K, *B]``."""
        plan = self._fused_plans()["qa"]
        if plan is not None:
            x = torch.cat([observation, chunk], -1)  # (*B, D + h*A)
            return _mlp_apply(plan, params, x, stacked=True).squeeze(-1)  # (K, *B)
        k = self.tensor_keys
        td = TensorDict({k.observation: observation, k.executed_chunk: chunk}, batch_size=observation.shape[:-1])
        return self._vmap_qa(td, params).get(k.state_action_value).squeeze(-1)  # (K, *B)

    def _q_noise(self, observation: torch.Tensor, noise: torch.Tensor, *, detach: bool = False) -> torch.Tensor:
        """``Q^W(s, w)``: ``[*B]``; ``detach``: its parameters get no gradient (the actor's loss)."""
        plan = self._fused_plans()["qw"]
        params = self.noise_qvalue_network_params
        if plan is not None:
            x = torch.cat([observation, noise], -1)  # (*B, D + H*A)
            return _mlp_apply(plan, params, x, stacked=False, detach=detach).squeeze(-1)  # (*B,)
        k = self.tensor_keys
        td = TensorDict({k.observation: observation, k.action: noise}, batch_size=observation.shape[:-1])
        with (params.detach() if detach else params).to_module(self.noise_qvalue_network):
            return self.noise_qvalue_network(td).get(k.state_action_value).squeeze(-1)  # (*B,)

    def _actor_sample(self, observation: torch.Tensor, *, reparameterize: bool):
        """``w ~ pi_W(.|s)`` and its log-probability: ``[*B, H*A]``, ``[*B]`` (no grad unless ``reparameterize``)."""
        fused = self._fused_plans()["actor"]
        if fused is not None:
            plan, extractor, prob = fused
            with torch.set_grad_enabled(reparameterize and torch.is_grad_enabled()):
                loc, scale = extractor(_mlp_apply(plan, self.actor_network_params, observation, stacked=False))
                dist = prob.distribution_class(loc=loc, scale=scale, **prob.distribution_kwargs)
                return rsample_and_log_prob(dist)  # (*B, H*A), (*B,)
        k = self.tensor_keys
        td = TensorDict({k.observation: observation}, batch_size=observation.shape[:-1])
        with set_exploration_type(ExplorationType.RANDOM), self.actor_network_params.to_module(self.actor_network):
            dist = self.actor_network.get_dist(td)
            if not reparameterize:
                with torch.no_grad():
                    return rsample_and_log_prob(dist)
            return rsample_and_log_prob(dist)  # (*B, H*A), (*B,)

    @torch.no_grad()
    def distill_pairs(self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None) -> TensorDictBase:
        """Write a row's distillation pair: ``w ~ N(0, I)`` clipped to the box, and ``pi_dp(s, w)_{0:h}``.

        Sets ``distill_noise`` ``[*B, H*A]`` and ``distill_chunk`` ``[*B, h*A]`` (decoded from the
        ``policy_observation``) in ``tensordict`` and returns it; ``generator`` draws the noise (default:
        the global RNG). What ``distill_cache=True`` reads instead of drawing and decoding per update.
        """
        k = self.tensor_keys
        policy_obs = self._get(tensordict, k.policy_observation)
        batch, noise_dim = policy_obs.shape[:-1], self.policy.horizon * self.policy.action_dim
        draw_on = policy_obs.device if generator is None else generator.device  # a CPU generator draws on the CPU
        w = torch.randn(*batch, noise_dim, generator=generator, dtype=policy_obs.dtype, device=draw_on)
        w = w.to(policy_obs.device).clamp(-self.noise_bound, self.noise_bound)  # (*B, H*A)
        rows = policy_obs.reshape(-1, policy_obs.shape[-1])  # (N, D_policy)
        chunk = decode_executed(self.policy, rows, w.reshape(rows.shape[0], noise_dim), self.action_steps)  # (N, h*A)
        tensordict.set(k.distill_noise, w)
        tensordict.set(k.distill_chunk, chunk.reshape(*batch, chunk.shape[-1]))  # (*B, h*A)
        return tensordict

    def td_target(self, tensordict: TensorDictBase, next_chunk: torch.Tensor | None = None) -> torch.Tensor:
        """``y = R + gamma^{h'} (1 - term) min_j target-Q^A_j(s', a')`` ``[*B]`` (no grad).

        ``a' = pi_dp(s', w')_{0:h}`` with ``w' ~ pi_W(.|s')``, unless ``next_chunk`` ``[*B, h*A]`` is given.
        """
        k, nxt = self.tensor_keys, keys.NEXT
        reward = self._get(tensordict, (nxt, k.reward)).squeeze(-1)  # (*B,)
        terminated = self._get(tensordict, (nxt, k.terminated)).squeeze(-1)
        steps = self._get(tensordict, (nxt, k.executed_steps)).squeeze(-1)
        next_obs = self._get(tensordict, (nxt, k.observation))
        with torch.no_grad():
            if next_chunk is None:
                next_noise, _ = self._actor_sample(next_obs, reparameterize=False)
                next_policy_obs = self._get(tensordict, (nxt, k.policy_observation))
                next_chunk = decode_executed(self.policy, next_policy_obs, next_noise, self.action_steps)  # (*B, h*A)
            next_q = self._q_action(next_obs, next_chunk, self.target_action_qvalue_network_params).min(0).values
            gamma = torch.as_tensor(self.gamma, dtype=next_q.dtype, device=next_q.device)
            discount = torch.pow(gamma, steps.to(next_q.dtype))
            return reward.to(next_q.dtype) + discount * (~terminated.bool()).to(next_q.dtype) * next_q

    def return_regression_loss(self, tensordict: TensorDictBase, returns: torch.Tensor) -> torch.Tensor:
        """``Q^A`` regressed on Monte Carlo returns ``[*B]`` of the executed chunks (a value-scale pre-fit).

        Summed over the ensemble, averaged over the batch, like ``loss_qvalue_action``. After such a
        pre-fit, copy the critics into their targets (:meth:`sync_target_critics`) so that the first TD
        targets bootstrap from the fitted values, not from the initial ones.
        """
        k, nxt = self.tensor_keys, keys.NEXT
        observation = self._get(tensordict, k.observation)
        chunk = self._get(tensordict, (nxt, k.executed_chunk))
        q_pred = self._q_action(observation, chunk, self.action_qvalue_network_params)  # (K, *B)
        target = returns.to(q_pred.dtype).expand_as(q_pred)
        return distance_loss(q_pred, target, loss_function=self.loss_function).sum(0).mean()

    @torch.no_grad()
    def noise_value(self, tensordict: TensorDictBase, noise: torch.Tensor) -> torch.Tensor:
        """``min_j Q^A_j(s, pi_dp(s, w)_{0:h})`` of candidate noises ``[N, *B, H*A]`` -> ``[N, *B]``.

        Each noise is decoded by the frozen policy (the chunk that would execute) and scored by the
        pessimistic action critic, the one trained on executed chunks; what
        :class:`~postbc.modules.best_of_n.RankedNoiseActor` ranks with. ``tensordict`` holds the
        observation ``[*B, D]`` (and the policy observation, if it is another key).
        """
        k = self.tensor_keys
        observation = self._get(tensordict, k.observation)
        policy_obs = self._get(tensordict, k.policy_observation)
        n, batch = noise.shape[0], noise.shape[1:-1]
        rows = n * math.prod(batch)
        obs = observation.expand(n, *observation.shape).reshape(rows, -1)  # (N*B, D)
        pobs = policy_obs.expand(n, *policy_obs.shape).reshape(rows, -1)  # (N*B, D_policy)
        chunk = decode_executed(self.policy, pobs, noise.reshape(rows, -1), self.action_steps)  # (N*B, h*A)
        q = self._q_action(obs, chunk, self.action_qvalue_network_params).min(0).values  # (N*B,)
        return q.reshape(n, *batch)  # (N, *B)

    @torch.no_grad()
    def sync_target_critics(self) -> None:
        """Copy ``Q^A``'s parameters into its target copy (a hard target update)."""
        self.target_action_qvalue_network_params.update_(self.action_qvalue_network_params.detach())

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k, nxt = self.tensor_keys, keys.NEXT
        observation = self._get(tensordict, k.observation)
        noise = self._get(tensordict, k.action)
        chunk = self._get(tensordict, (nxt, k.executed_chunk))
        next_obs = self._get(tensordict, (nxt, k.observation))

        # one batched decode (2B rows) for the TD target's next chunk and the distillation chunk; B rows
        # when the distillation pairs come with the batch (distill_cache)
        with torch.no_grad():
            next_noise, _ = self._actor_sample(next_obs, reparameterize=False)  # (*B, H*A)
            next_policy_obs = self._get(tensordict, (nxt, k.policy_observation))
            if self.distill_cache:
                w, chunk_w = self._get(tensordict, k.distill_noise), self._get(tensordict, k.distill_chunk)
                next_chunk = decode_executed(self.policy, next_policy_obs, next_noise, self.action_steps)  # (B, h*A)
            else:
                w = torch.randn_like(noise).clamp(-self.noise_bound, self.noise_bound)  # w ~ N(0, I) in the box
                policy_obs = torch.cat([next_policy_obs, self._get(tensordict, k.policy_observation)], 0)  # (2B, D)
                both = decode_executed(
                    self.policy, policy_obs, torch.cat([next_noise, w], 0), self.action_steps
                )  # (2B, h*A)
                next_chunk, chunk_w = both.split(observation.shape[0], 0)  # (B, h*A) each

        # Q^A: TD on the executed chunks
        target = self.td_target(tensordict, next_chunk)  # (*B,)
        q_pred = self._q_action(observation, chunk, self.action_qvalue_network_params)  # (K, *B)
        loss_qa = distance_loss(q_pred, target.expand_as(q_pred), loss_function=self.loss_function).sum(0).mean()
        tensordict.set(k.priority, (q_pred.detach() - target).abs().max(0).values)

        # Q^W: distill Q^A over the fresh noise w
        with torch.no_grad():
            q_w_all = self._q_action(observation, chunk_w, self.action_qvalue_network_params)  # (K, *B)
            distill_target = q_w_all.min(0).values if self.distill == "min" else q_w_all.mean(0)
        q_noise = self._q_noise(observation, w)
        loss_qw = distance_loss(q_noise, distill_target, loss_function=self.loss_function).mean()

        # actor: maximize Q^W (its parameters detached) with a SAC temperature
        w_pi, log_prob = self._actor_sample(observation, reparameterize=True)
        q_pi = self._q_noise(observation, w_pi, detach=True)
        loss_actor = (self._alpha * log_prob - q_pi).mean()
        loss_alpha = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()

        return TensorDict(
            {
                "loss_qvalue_action": loss_qa,
                "loss_qvalue_noise": loss_qw,
                "loss_actor": loss_actor,
                "loss_alpha": loss_alpha,
                "alpha": self._alpha,
                "entropy": -log_prob.detach().mean(),
                "q_action": q_pred.detach().mean(),
                "q_noise": q_noise.detach().mean(),
                "td_target": target.mean(),
                "distill_gap": (q_noise.detach() - distill_target).abs().mean(),
            },
            batch_size=[],
        )
