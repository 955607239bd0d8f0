"""One optimizer step on a DSRL loss: :class:`DSRLUpdater`, what :class:`~postbc.train.finetune_dsrl.DSRLFinetuner`
trains with (Adam per parameter group, gradient clipping per group, ``SoftUpdate`` of the target critics)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import SoftUpdate


class DSRLUpdater:
    """One optimizer step on a DSRL loss: Adam per parameter group, gradient clipping, ``SoftUpdate``.

    Groups: the actor (``actor_network_params``), the temperature (``log_alpha``) and the critics
    (every other trainable parameter of the loss: ``Q`` for SAC, ``Q^A`` and ``Q^W`` for DSRL-NA).
    One step minimizes the sum of the loss's ``loss_*`` outputs; the losses detach what must not
    receive a gradient (the critics in the actor loss, the log-prob in the temperature loss).

    Args:
        loss: ``SACLoss`` or :class:`~postbc.losses.dsrl_na.DSRLNALoss`.
        lr: the critics' Adam learning rate.
        actor_lr: the actor's Adam learning rate (default ``lr``).
        alpha_lr: the temperature's Adam learning rate (default ``lr``).
        tau: Polyak rate of the target critics (``SoftUpdate(loss, tau=tau)``).
        max_grad_norm: max gradient norm per group (None: no clipping).

    >>> from torchrl.envs import TransformedEnv
    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.losses.dsrl import make_dsrl_na
    >>> from postbc.modules.diffusion import DiffusionPolicy
    >>> from postbc.transforms import ExecuteChunk
    >>> from postbc.transforms.noise_to_action import NoiseToAction
    >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
    >>> _ = env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, width=16, num_blocks=1)))
    >>> actor, qa, qw, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    >>> updater = DSRLUpdater(loss, lr=1e-3)
    >>> stats = updater.update(env.rollout(8, actor, break_when_any_done=False))
    >>> sorted(updater.optimizers), updater.num_updates
    (['actor', 'alpha', 'critic'], 1)
    """

    def __init__(
        self,
        loss: nn.Module,
        *,
        lr: float = 3e-4,
        actor_lr: float | None = None,
        alpha_lr: float | None = None,
        tau: float = 0.005,
        max_grad_norm: float | None = None,
    ) -> None:
        self.loss = loss
        groups: dict[str, list[nn.Parameter]] = {"actor": [], "critic": [], "alpha": []}
        for name, p in loss.named_parameters():
            if not p.requires_grad:
                continue
            if name.startswith("actor_network_params"):
                groups["actor"].append(p)
            elif name == "log_alpha":
                groups["alpha"].append(p)
            else:
                groups["critic"].append(p)
        if not groups["actor"] or not groups["critic"]:
            raise ValueError(
                f"DSRLUpdater: the loss needs trainable actor and critic parameters; got "
                f"{ {k: len(v) for k, v in groups.items()} }"
            )
        rates = {
            "actor": lr if actor_lr is None else actor_lr,
            "critic": lr,
            "alpha": lr if alpha_lr is None else alpha_lr,
        }
        self.optimizers = {k: torch.optim.Adam(v, lr=rates[k]) for k, v in groups.items() if v}
        self.groups = groups
        self.target_updater = SoftUpdate(loss, tau=tau)
        self.max_grad_norm = max_grad_norm
        self.num_updates = 0

    def update(self, batch: TensorDictBase, *, critic_only: bool = False) -> dict[str, float]:
        """One gradient step on ``batch``; returns the scalar outputs of the loss (floats) and grad norms.

        With ``critic_only`` only the critic losses are minimized, so the actor and the temperature get
        no gradient and keep their values: the critic pre-fit on warm-up data, which evaluates the
        behaviour policy.
        """
        out = self.loss(batch)
        skipped = ("loss_actor", "loss_alpha") if critic_only else ()
        total = sum(v for k, v in out.items() if k.startswith("loss_") and k not in skipped)
        stats = {k: float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.numel() == 1}
        stats.update(self.apply_gradients(total))
        self.target_updater.step()
        self.num_updates += 1
        return stats

    def apply_gradients(self, total: torch.Tensor, groups: tuple[str, ...] | None = None) -> dict[str, float]:
        """Backpropagate ``total`` and step the optimizers of ``groups`` (all: None), clipping each group's norm.

        Targets and ``num_updates`` are left alone (:meth:`update` moves them). Returns ``grad_norm_<group>``.
        """
        names = list(self.optimizers) if groups is None else list(groups)
        for name in names:
            self.optimizers[name].zero_grad(set_to_none=True)
        total.backward()
        limit = self.max_grad_norm if self.max_grad_norm is not None else float("inf")
        norms = {f"grad_norm_{n}": float(torch.nn.utils.clip_grad_norm_(self.groups[n], limit)) for n in names}
        for name in names:
            self.optimizers[name].step()  # parameters without a gradient (the actor's during a pre-fit) are skipped
        return norms

    def state_dict(self) -> dict[str, Any]:
        return {"optimizers": {k: v.state_dict() for k, v in self.optimizers.items()}, "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if set(state["optimizers"]) != set(self.optimizers):
            raise KeyError(
                f"optimizer groups differ: checkpoint {sorted(state['optimizers'])}, here {sorted(self.optimizers)}"
            )
        for k, v in state["optimizers"].items():
            self.optimizers[k].load_state_dict(v)
        self.num_updates = int(state["num_updates"])
