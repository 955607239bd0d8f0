"""DPPO: PPO with one clipped ratio per (env sample, finetuned denoising step) (Ren et al., ICLR 2025).

For an env sample ``b`` (one executed chunk) with advantage ``A_b`` and the ``K'`` finetuned reverse
steps ``k = 0..K'-1`` (noisiest first) of a :class:`~postbc.modules.dppo.DiffusionChainActor`,

.. math::

    r_{b,k} = \\exp(\\ell_{b,k}^{\\theta} - \\ell_{b,k}^{\\text{old}}), \\qquad
    \\tilde A_{b,k} = \\gamma_{\\text{denoise}}^{K'-1-k} A_b,

    \\mathcal{L}_\\pi = -\\frac{1}{B K'} \\sum_{b,k} \\min\\big(r_{b,k} \\tilde A_{b,k},\\
    \\operatorname{clip}(r_{b,k}, 1 - \\epsilon_k, 1 + \\epsilon_k) \\tilde A_{b,k}\\big)

The last (cleanest) step gets weight 1 and earlier steps are discounted by ``gamma_denoise`` (0.99)
per remaining step (DPPO's denoising-MDP discount). The clip range is scheduled across the steps,
from ``clip_epsilon[0]`` (1e-3) at the first, noisiest finetuned step to ``clip_epsilon[1]`` (1e-2)
at the last one, ``eps_k = e0 + (e1 - e0) (exp(c u_k) - 1) / (exp(c) - 1)``, ``u_k = k / (K'-1)``,
``c = clip_epsilon_rate`` (3; DPPO's ``clip_ploss_coef_rate``). The critic ``V(s)`` sees the env
state only and its loss (``critic_coeff * smooth_l1(V, value_target)``) is taken once per env sample;
there is no entropy bonus (the std floor ``min_std`` sets the exploration).

Advantages come from TorchRL's :class:`~torchrl.objectives.value.GAE` on chunk-level transitions:
the discount of a transition is ``gamma ** h`` with ``h = ("next", "executed_steps")`` (GAE's
``steps_to_next_obs`` key, set by :meth:`DPPOLoss.make_value_estimator`), so a chunk cut short by
the end of an episode bootstraps with the right power; ``lmbda`` is applied once per decision.
The chunk's reward must be the in-chunk discounted sum with the same ``gamma``
(:class:`~postbc.transforms.ExecuteChunk` ``(h, gamma)``).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.modules import MLP, ValueOperator
    >>> from postbc.modules import DiffusionPolicy
    >>> from postbc.modules.dppo import DiffusionChainActor
    >>> actor = DiffusionChainActor(DiffusionPolicy(3, 2, horizon=2, width=16, num_blocks=1), finetune_steps=3)
    >>> critic = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[16]), in_keys=["observation"])
    >>> loss = DPPOLoss(actor, critic)
    >>> data = actor(TensorDict(observation=torch.randn(8, 3), batch_size=[8]))
    >>> data["advantage"], data["value_target"] = torch.randn(8, 1), torch.randn(8, 1)
    >>> out = loss(data)
    >>> (out["loss_objective"] + out["loss_critic"]).backward()
    >>> out["ratio_per_step"].shape, round(float(out["max_ratio"]), 5)
    (torch.Size([3]), 1.0)
"""

from __future__ import annotations

import math
from contextlib import nullcontext

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import ValueEstimators

from postbc import keys


def clip_epsilon_schedule(num_steps: int, first: float = 1e-3, last: float = 1e-2, rate: float = 3.0) -> torch.Tensor:
    """DPPO's per-step clip range ``[K']``: ``first`` at the noisiest finetuned step -> ``last`` at the final one.

    ``eps_k = first + (last - first) (exp(rate u_k) - 1) / (exp(rate) - 1)``, ``u_k = k / (K' - 1)``
    (``rate = 0``: linear).

    >>> [round(e, 4) for e in clip_epsilon_schedule(3).tolist()]
    [0.001, 0.0026, 0.01]
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if first <= 0 or last <= 0:
        raise ValueError(f"clip epsilons must be > 0, got ({first}, {last})")
    if num_steps == 1:
        return torch.tensor([float(last)])
    u = torch.arange(num_steps, dtype=torch.float64) / (num_steps - 1)  # (K',)
    w = u if rate == 0 else (torch.exp(rate * u) - 1) / (math.exp(rate) - 1)
    return (first + (last - first) * w).float()


class DPPOLoss(ClipPPOLoss):
    """ClipPPOLoss over the denoising chain of a :class:`~postbc.modules.dppo.DiffusionChainActor`.

    Args:
        actor_network: a ``DiffusionChainActor`` (either ``per_step``: the loss reads the per-step
            log-probs ``[*B, K']``, "step_log_prob", or "action_log_prob" of a ``per_step=True`` actor).
        critic_network: ``V(s)`` on the env state, writing "state_value" ``[*B, 1]``.
        clip_epsilon: ``(first, last)`` clip range of the noisiest / last finetuned step (DPPO: 1e-3, 1e-2).
        clip_epsilon_rate: curvature of the schedule (see :func:`clip_epsilon_schedule`).
        gamma_denoise: per-step discount of the advantage inside the chain (0.99).
        normalize_advantage: standardize the advantage over the batch (DPPO does).
        executed_steps_key: the chunk length key used as GAE's ``steps_to_next_obs``.
        **kwargs: passed to :class:`~torchrl.objectives.ClipPPOLoss` (``critic_coeff``,
            ``loss_critic_type``, ``clip_value``, ...); ``entropy_bonus`` is forced off (the chain's
            entropy is fixed by the schedule and ``min_std``: a bonus has no gradient).

    Keys read: "observation", "chain", "step_log_prob" ``[*B, K']`` (behaviour, no grad), and
    "advantage"/"value_target" ``[*B, 1]`` (or the ``next`` keys, then GAE runs inside).
    Output: "loss_objective", "loss_critic" (differentiable), and detached "clip_fraction",
    "kl_approx", "max_ratio", "mean_ratio", "ratio_per_step" ``[K']``, "explained_variance".
    """

    def __init__(
        self,
        actor_network,
        critic_network,
        *,
        clip_epsilon: tuple[float, float] = (1e-3, 1e-2),
        clip_epsilon_rate: float = 3.0,
        gamma_denoise: float = 0.99,
        normalize_advantage: bool = True,
        executed_steps_key: NestedKey = (keys.NEXT, keys.EXECUTED_STEPS),
        **kwargs,
    ) -> None:
        if kwargs.pop("entropy_bonus", False):
            raise ValueError(
                "DPPOLoss has no entropy bonus (the chain's entropy is fixed by the schedule and min_std, so a bonus "
                "has no gradient); set the exploration with the actor's min_std"
            )
        for name in ("delay_actor", "max_importance_ratio"):
            if kwargs.get(name):
                raise ValueError(f"DPPOLoss does not support {name}")
        kp = getattr(actor_network, "finetune_steps", None)
        if kp is None or not hasattr(actor_network, "get_dist"):
            raise TypeError("DPPOLoss needs a DiffusionChainActor (finetune_steps, get_dist)")
        if not 0 < gamma_denoise <= 1:
            raise ValueError(f"gamma_denoise must be in (0, 1], got {gamma_denoise}")
        first, last = clip_epsilon
        super().__init__(
            actor_network,
            critic_network,
            clip_epsilon=float(last),
            entropy_bonus=False,
            normalize_advantage=normalize_advantage,
            **kwargs,
        )
        key_attr = "log_prob_key" if getattr(actor_network, "per_step", False) else "step_log_prob_key"
        per_step_key = getattr(actor_network, key_attr, None)
        if per_step_key is not None:  # per-step behaviour log-probs [*B, K'], not log_prob_keys
            self.set_keys(sample_log_prob=per_step_key)
        self.executed_steps_key = executed_steps_key
        self.gamma_denoise = float(gamma_denoise)
        eps = clip_epsilon_schedule(kp, first, last, clip_epsilon_rate)  # (K',)
        self.register_buffer("step_clip_epsilon", eps.unsqueeze(-1))  # (K', 1)
        weights = gamma_denoise ** torch.arange(kp - 1, -1, -1, dtype=torch.float64)  # (K',) gamma^(K'-1-k)
        self.register_buffer("denoise_weight", weights.float().unsqueeze(-1))  # (K', 1)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """As ClipPPOLoss (GAE by default), then discount each transition by ``gamma ** executed_steps``."""
        super().make_value_estimator(value_type, **hyperparams)
        if self.executed_steps_key is not None:
            self._value_estimator.set_keys(steps_to_next_obs=self.executed_steps_key)
        return self

    def _get_cur_log_prob(self, tensordict: TensorDictBase, params=None):
        """The current per-step log-probs ``[*B, K']`` of the stored chain, whatever the actor's ``per_step``."""
        if params is None:
            params = self.actor_network_params
        with params.to_module(self.actor_network, preserve_module_state=False) if self.functional else nullcontext():
            dist = self.actor_network.get_dist(tensordict)
        chain = tensordict.get(self.tensor_keys.action)
        if chain.requires_grad:
            raise RuntimeError(f"tensordict stored {self.tensor_keys.action} requires grad.")
        return dist.log_prob_per_step(chain), dist, False

    @property
    def out_keys(self):
        return [
            "loss_objective", "loss_critic", "clip_fraction", "kl_approx", "max_ratio", "mean_ratio",
            "ratio_per_step", "explained_variance",
        ]  # fmt: skip

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.clone(False)
        advantage = tensordict.get(self.tensor_keys.advantage, None)
        if advantage is None:
            self.value_estimator(
                tensordict,
                params=self._cached_critic_network_params_detached,
                target_params=self.target_critic_network_params,
            )
            advantage = tensordict.get(self.tensor_keys.advantage)
        if advantage.shape[-1] != 1:
            raise ValueError(
                f"DPPOLoss: {self.tensor_keys.advantage!r} must be [*B, 1] (one per env sample), "
                f"got {tuple(advantage.shape)}"
            )
        advantage = self._maybe_normalize_advantage(advantage, tensordict, update_norm=False)
        log_weight, _, kl_approx, _ = self._log_weight(tensordict, adv_shape=advantage.shape[:-1])
        kp = self.step_clip_epsilon.shape[0]
        if log_weight.shape[-2:] != (kp, 1):
            raise ValueError(
                f"DPPOLoss: the actor's log-prob has shape {tuple(log_weight.shape[:-1])}; expected [*B, {kp}] "
                "(one per finetuned denoising step)"
            )
        adv = advantage.unsqueeze(-2) * self.denoise_weight  # (*B, K', 1)
        eps = self.step_clip_epsilon  # (K', 1)
        clipped = torch.maximum(torch.minimum(log_weight, eps.log1p()), (-eps).log1p())
        gain = torch.minimum(log_weight.exp() * adv, clipped.exp() * adv)  # (*B, K', 1)
        td_out = TensorDict({"loss_objective": -gain.mean()})
        with torch.no_grad():
            ratio = log_weight.exp()
            td_out.set("clip_fraction", (clipped != log_weight).float().mean())
            td_out.set("kl_approx", kl_approx.mean())
            td_out.set("max_ratio", ratio.max())
            td_out.set("mean_ratio", ratio.mean())
            td_out.set("ratio_per_step", ratio.reshape(-1, kp).mean(0))  # (K',)
        if self._has_critic:
            loss_critic, _, explained_variance = self.loss_critic(tensordict)
            td_out.set("loss_critic", loss_critic.mean())
            if explained_variance is not None:
                td_out.set("explained_variance", explained_variance.detach().mean())
        self._clear_weakrefs(
            tensordict,
            td_out,
            "actor_network_params",
            "critic_network_params",
            "target_actor_network_params",
            "target_critic_network_params",
        )
        return td_out


def make_dppo(
    policy,
    *,
    finetune_steps: int,
    action_steps: int | None = None,
    critic_width: int = 256,
    critic_layers: int = 2,
    clip_epsilon: tuple[float, float] = (1e-3, 1e-2),
    observation_key: NestedKey = keys.OBSERVATION,
    **actor_kwargs,
):
    """The TorchRL pieces of DPPO: ``(actor, critic, loss)`` for :func:`postbc.train.finetune_dppo`.

    ``actor`` is a :class:`~postbc.modules.dppo.DiffusionChainActor` over a frozen copy of ``policy``
    whose last ``finetune_steps`` reverse steps are trained (``actor_kwargs`` go to it: ``sampler``,
    ``eta``, ``min_std``, ...); ``critic`` is a TorchRL ``ValueOperator`` over an MLP of
    ``critic_layers`` x ``critic_width`` reading ``observation_key``; ``loss`` is :class:`DPPOLoss`.

    Example:
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=4)
        >>> actor, critic, loss = make_dppo(policy, finetune_steps=2, action_steps=2, critic_width=16)
        >>> actor.finetune_steps, actor.action_steps, loss.critic_network is critic
        (2, 2, True)
    """
    from torchrl.modules import MLP, ValueOperator

    from postbc.modules.dppo import DiffusionChainActor

    actor = DiffusionChainActor(policy, finetune_steps=finetune_steps, action_steps=action_steps,
                                observation_key=observation_key, **actor_kwargs)  # fmt: skip
    mlp = MLP(in_features=int(policy.obs_dim), out_features=1, num_cells=[critic_width] * critic_layers)
    critic = ValueOperator(mlp, in_keys=[observation_key])
    return actor, critic, DPPOLoss(actor, critic, clip_epsilon=clip_epsilon)
