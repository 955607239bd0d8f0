"""DSRL-NA (noise aliasing): :class:`DSRLNALoss`, an action critic ensemble ``Q^A(s, a)`` TD-trained on the
executed chunks, a noise critic ``Q^W(s, w)`` distilled from it over fresh noise, and a SAC noise actor on ``Q^W``.

Its four objectives are derived in :mod:`postbc.losses.dsrl`, which also builds it on a
:class:`~postbc.transforms.noise_to_action.NoiseToAction` env (:func:`~postbc.losses.dsrl.make_dsrl_na`). With
``fused=True`` the actor and the critics run as plain tensor code on their parameters
(:mod:`postbc.modules.mlp`'s fused evaluation) when they are :class:`~postbc.modules.mlp.MLP` s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _vmap_func, distance_loss

from postbc import keys
from postbc.modules.mlp import _mlp_apply, _mlp_plan
from postbc.transforms.noise_to_action import check_noise_policy, decode_executed

AGGREGATES = ("min", "mean")


# ------------------------------------------------------------------------------------ DSRL-NA
class DSRLNALoss(LossModule):
    """DSRL with noise aliasing: action critics ``Q^A``, a distilled noise critic ``Q^W``, a noise actor.

    See :mod:`postbc.losses.dsrl` for the four objectives.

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
        >>> from torchrl.modules import TanhNormal, ValueOperator
        >>> from postbc.modules.diffusion import DiffusionPolicy
        >>> from postbc.modules.mlp import MLP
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
