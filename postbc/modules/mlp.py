"""The LayerNorm + Tanh MLP of DSRL's actors and critics (:mod:`postbc.losses.dsrl`), with fast CPU kernels.

Also its fused evaluation: :func:`_mlp_plan` and :func:`_mlp_apply` run an :class:`MLP` as plain tensor code on
functional parameters (one ``Q^A`` head per slice of a stacked ensemble, no ``vmap``), what
:class:`~postbc.losses.dsrl_na.DSRLNALoss` does with ``fused=True``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from postbc.modules.backbones import Linear, Mish, Tanh, linear

__all__ = ["MLP"]


class MLP(nn.Module):
    """``num_layers`` x (Linear -> LayerNorm -> Tanh) then a Linear head (DSRL's critic architecture).

    Several inputs are concatenated on the last dim first (so a ``ValueOperator`` can pass ``(s, a)``).
    The Tanh is :class:`~postbc.modules.backbones.Tanh` (``torch.tanh`` within 2.5e-7, ~4x faster on a
    CPU) and the Linear :class:`~postbc.modules.backbones.Linear` (its matmul in oneDNN, ~2x MKL's rate
    here); ``activation=nn.Tanh, linear=nn.Linear`` gives PyTorch's own modules (the same parameters).

    >>> MLP(3, 1, hidden=8, num_layers=2)(torch.zeros(5, 1), torch.zeros(5, 2)).shape
    torch.Size([5, 1])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        hidden: int = 256,
        num_layers: int = 3,
        layer_norm: bool = True,
        activation: type[nn.Module] = Tanh,
        linear: type[nn.Linear] = Linear,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        dim = in_dim
        for _ in range(num_layers):
            layers += [linear(dim, hidden), nn.LayerNorm(hidden) if layer_norm else nn.Identity(), activation()]
            dim = hidden
        layers.append(linear(dim, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)  # (*B, sum of input dims)
        return self.net(x)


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
