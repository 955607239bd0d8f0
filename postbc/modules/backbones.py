"""Plain ``nn.Module`` backbones: a residual MLP and a time-conditioned denoiser built on it.

These are wrapped by the policies in :mod:`postbc.modules`; they know nothing about tensordicts,
normalization or chunks (inputs are flat ``[*B, F]`` tensors).

The residual MLP follows the state-based networks of DPPO / DSRL (Ren et al. 2025; Wagenmaker et
al. 2025): ``h = W_in x``, then ``num_blocks`` times ``h = h + W_2 mish(W_1 LN(h))``, then
``y = W_out mish(LN(h))``.

The activation is :class:`Mish`, ``x tanh(softplus(x))`` evaluated from one sigmoid (:func:`mish`): on one
CPU thread PyTorch's ``F.mish`` (its ``exp``, ``log1p`` and ``tanh``) costs ~40% of the 256-wide matmul
next to it, as much as that matmul in oneDNN; this one is 2-3x cheaper and within 1e-6 of it.
:class:`Tanh` is the same rewrite of ``tanh``. The linear layers are :class:`Linear`: ``nn.Linear``
with its matmul in oneDNN, ~2x MKL's rate on these CPUs. ``activation=nn.Mish, linear=nn.Linear``
builds the networks as PyTorch's own modules compute them (the same parameters; outputs within float
rounding).

Example:
    >>> import torch
    >>> net = ResidualMLP(5, 3, width=16, num_blocks=2)
    >>> net(torch.randn(4, 5)).shape
    torch.Size([4, 3])
    >>> den = DenoisingMLP(action_size=6, cond_dim=5, width=16, num_blocks=2)
    >>> den(torch.randn(4, 6), torch.randint(0, 100, (4,)), torch.randn(4, 5)).shape
    torch.Size([4, 6])
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


# ------------------------------------------------------------------------------------ activations
def _mish_value(x: torch.Tensor) -> torch.Tensor:
    """``x tanh(softplus(x))`` from ``z = sigmoid(-|x|)`` (no grad; its temporaries are written in place).

    With ``q = sigmoid(-x)``, ``tanh(softplus(x)) = (1 - q^2) / (1 + q^2)``; each sign gets the form that
    keeps its digits: ``x >= 0`` (``q = z``): ``x - 2 x z^2 / (1 + z^2)`` (the last rounding is the subtraction
    from ``x``, so the result is within an ulp of ``x``'s scale); ``x < 0`` (``sigmoid(x) = z``):
    ``x p / (2 - p)`` with ``p = z (2 - z)``, small values computed as such (no cancellation). The two parts
    are taken on ``max(x, 0)`` and ``min(x, 0)`` and added, one of them an exact zero (no branch, no mask).
    """
    z = x.abs().neg_().sigmoid_()  # sigmoid(-|x|) in (0, 1/2]
    zz = z * z
    p = z.mul_(2).sub_(zz)  # z (2 - z)
    neg = x.clamp(max=0).mul_(p)
    neg.div_(p.neg_().add_(2))  # min(x, 0) p / (2 - p)
    pos = x.clamp(min=0)
    t = zz.mul(pos)
    pos.addcdiv_(t, zz.add_(1), value=-2)  # max(x, 0) (1 - 2 z^2 / (1 + z^2))
    return pos.add_(neg)


def _mish_slope(x: torch.Tensor) -> torch.Tensor:
    """``d mish / dx = t + x sigmoid(x) (1 - t^2)``, ``t = tanh(softplus(x)) = (1 - q^2) / (1 + q^2)``.

    ``q = 1 - sigmoid(x)``. Written with differentiable out-of-place ops, so a second derivative flows through it.
    """
    s = torch.sigmoid(x)
    qq = (1 - s) ** 2
    den = 1 + qq
    t = (1 - qq) / den
    return t + x * s * (4 * qq / (den * den))  # 1 - t^2 = 4 q^2 / (1 + q^2)^2


class _MishFunction(torch.autograd.Function):
    """:func:`_mish_value` forward, :func:`_mish_slope` backward (saves only the input)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return _mish_value(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[0])

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad * _mish_slope(x)


MISH_MIN_NUMEL = 16384
"""Smaller tensors (one decision's decode: 256 numbers) take ``F.mish`` itself: its one call is cheaper there."""
TANH_MIN_NUMEL = 1024
"""The same for :func:`tanh` (``torch.tanh`` below this many elements)."""


def mish(x: torch.Tensor) -> torch.Tensor:
    """``x tanh(softplus(x))`` (Misra 2019), within 1e-6 of ``F.mish`` on float32 and 2-3x faster on a CPU.

    One sigmoid and a few multiply-adds instead of ``F.mish``'s ``exp``, ``log1p`` and ``tanh`` (see
    :func:`_mish_value` for the forms that keep the digits of each sign; no overflow, no threshold).
    The gradient is the analytic one, ``t + x sigmoid(x) (1 - t^2)``. Finite inputs (``+inf`` gives
    nan, where ``F.mish`` gives inf). Tensors under :data:`MISH_MIN_NUMEL` elements go to ``F.mish``.

    >>> import torch.nn.functional as F
    >>> x = torch.linspace(-30, 30, 100001)
    >>> bool((mish(x) - F.mish(x)).abs().max() <= 1e-6)
    True
    """
    if x.numel() < MISH_MIN_NUMEL:
        return F.mish(x)
    if torch.is_grad_enabled():  # (not x.requires_grad: under vmap or grad transforms it reads False)
        return _MishFunction.apply(x)
    return _mish_value(x)


class Mish(nn.Module):
    """``nn.Mish`` computed by :func:`mish` (same values within 1e-6, same gradient within float rounding).

    >>> Mish()(torch.tensor([-1.0, 0.0, 2.0])).tolist()  # doctest: +ELLIPSIS
    [-0.303..., 0.0, 1.943...]
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)


class _TanhFunction(torch.autograd.Function):
    """``2 sigmoid(2x) - 1`` forward, ``g (1 - y^2)`` backward (saves only the output)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(2 * x).mul_(2).sub_(1)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return grad * (1 - y * y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x) = 2 sigmoid(2x) - 1``: within 2.5e-7 of ``torch.tanh`` (absolute) and ~4x faster on a CPU.

    The sigmoid form rounds near 1/2, so a tiny ``tanh`` carries an absolute, not a relative, rounding
    of ~1e-7 (what a following matmul adds anyway). Gradient ``1 - tanh^2``, from the output. Tensors
    under :data:`TANH_MIN_NUMEL` elements go to ``torch.tanh``.

    >>> x = torch.linspace(-20, 20, 10001)
    >>> bool((tanh(x) - torch.tanh(x)).abs().max() <= 2.5e-7)
    True
    """
    if x.numel() < TANH_MIN_NUMEL:
        return torch.tanh(x)
    if torch.is_grad_enabled():
        return _TanhFunction.apply(x)
    return torch.sigmoid(2 * x).mul_(2).sub_(1)


class Tanh(nn.Module):
    """``nn.Tanh`` computed by :func:`tanh` (within 2.5e-7; gradient ``1 - tanh^2``).

    >>> Tanh()(torch.tensor([0.0, 1.0])).tolist()  # doctest: +ELLIPSIS
    [0.0, 0.761...]
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)


# ------------------------------------------------------------------------------------ linear layers
_LINEAR_POINTWISE = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
ONEDNN_MIN_ROWS = 32
"""Fewer rows than this stay on ``F.linear`` (one decision's decode: oneDNN's call costs more than a GEMV)."""


def _onednn_ok(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether :func:`linear` sends ``x @ weight^T`` to oneDNN: float32 on a CPU, enough rows, eager, no functorch."""
    return (
        _LINEAR_POINTWISE is not None
        and not torch.compiler.is_compiling()  # inductor picks its own GEMM (oneDNN with freezing)
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and x.device.type == "cpu"
        and weight.device.type == "cpu"
        and x.dim() >= 2
        and x.numel() >= ONEDNN_MIN_ROWS * x.shape[-1] > 0
        and torch.backends.mkldnn.is_available()
        and not torch._C._functorch.is_functorch_wrapped_tensor(x)
        and not torch._C._functorch.is_functorch_wrapped_tensor(weight)
    )


def _onednn_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    return _LINEAR_POINTWISE(x, weight, bias, "none", [], "")


class _OneDNNLinearFunction(torch.autograd.Function):
    """``x W^T + b`` forward and its three products backward, each one oneDNN GEMM (float32, IEEE)."""

    @staticmethod
    def forward(x, weight, bias):
        return _onednn_linear(x, weight, bias)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        g = grad.reshape(-1, grad.shape[-1])  # (N, out)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = _onednn_linear(g, weight.t(), None).reshape(x.shape)  # g W: (N, in) -> (*B, in)
        if ctx.needs_input_grad[1]:
            grad_w = _onednn_linear(g.t(), x.reshape(-1, x.shape[-1]).t(), None)  # g^T x: (out, in)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = g.sum(0)  # (out,)
        return grad_x, grad_w, grad_b


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear`` with the matmul in oneDNN on a CPU (float32): the same product, ~2x the rate of MKL's here.

    On this project's machines (AMD EPYC with AVX-512) PyTorch's ``addmm`` (MKL) reaches 60-100 GFLOP/s on
    one thread at the networks' 256-wide shapes, oneDNN 120-200 (``benchmarks/na_update_cost.py``). The
    result is the same IEEE float32 product summed in another order (within float rounding of ``F.linear``).
    Falls back to ``F.linear`` off the CPU, for other dtypes, below :data:`ONEDNN_MIN_ROWS` rows and under
    ``torch.func`` transforms. Differentiable once (the backward is three oneDNN products).

    >>> x, w, b = torch.randn(64, 8), torch.randn(4, 8), torch.randn(4)
    >>> bool((linear(x, w, b) - torch.nn.functional.linear(x, w, b)).abs().max() < 1e-5)
    True
    """
    if not _onednn_ok(x, weight):
        return F.linear(x, weight, bias)
    needs_grad = x.requires_grad or weight.requires_grad or (bias is not None and bias.requires_grad)
    if torch.is_grad_enabled() and needs_grad:
        return _OneDNNLinearFunction.apply(x, weight, bias)
    return _onednn_linear(x, weight, bias)


class Linear(nn.Linear):
    """``nn.Linear`` computed by :func:`linear` (oneDNN on a CPU); the same parameters and state dict.

    >>> layer = Linear(8, 4)
    >>> x = torch.randn(64, 8)
    >>> bool((layer(x) - torch.nn.functional.linear(x, layer.weight, layer.bias)).abs().max() < 1e-5)
    True
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear(x, self.weight, self.bias)


# ------------------------------------------------------------------------------------ networks

class ResidualBlock(nn.Module):
    """Pre-norm residual block ``h + W_2 act(W_1 LN(h))`` (optional dropout)."""

    def __init__(
        self,
        width: int,
        *,
        activation: type[nn.Module] = Mish,
        dropout: float = 0.0,
        linear: type[nn.Linear] = Linear,
    ) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(width),
            linear(width, width),
            activation(),
            nn.Dropout(dropout) if dropout > 0 else nn.Identity(),
            linear(width, width),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.net(h)


class ResidualMLP(nn.Module):
    """Residual MLP ``[*B, in_dim] -> [*B, out_dim]``.

    Args:
        in_dim: the input size.
        out_dim: the output size.
        width: hidden width (default 256, sized for a CPU; the PostBC paper uses 512-1024).
        num_blocks: residual blocks (default 3).
        activation: activation class (default :class:`Mish`; ``nn.Mish`` computes the same within 1e-6).
        dropout: dropout inside the blocks (default 0).
        linear: linear layer class (default :class:`Linear`, oneDNN on a CPU; ``nn.Linear``: the same
            parameters, PyTorch's own matmul).

    >>> ResidualMLP(3, 2, width=8, num_blocks=1)(torch.zeros(2, 3)).shape
    torch.Size([2, 2])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        width: int = 256,
        num_blocks: int = 3,
        activation: type[nn.Module] = Mish,
        dropout: float = 0.0,
        linear: type[nn.Linear] = Linear,
    ) -> None:
        super().__init__()
        if min(in_dim, out_dim, width) < 1 or num_blocks < 0:
            raise ValueError(
                f"ResidualMLP: bad sizes in_dim={in_dim}, out_dim={out_dim}, width={width}, num_blocks={num_blocks}"
            )
        self.in_dim, self.out_dim = in_dim, out_dim
        self.inp = linear(in_dim, width)
        self.blocks = nn.Sequential(
            *[ResidualBlock(width, activation=activation, dropout=dropout, linear=linear) for _ in range(num_blocks)]
        )
        self.out = nn.Sequential(nn.LayerNorm(width), activation(), linear(width, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.blocks(self.inp(x)))


class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style embedding of a scalar time: ``[sin(s t w_k), cos(s t w_k)]``, ``w_k = P^(-k/(d/2))``.

    Args:
        dim: embedding size (even).
        scale: multiplies ``t`` first (1 for integer diffusion steps; ~1000 for flow times in [0, 1]).
        max_period: ``P`` (default 10000).

    >>> SinusoidalTimeEmbedding(8)(torch.tensor([0., 5.])).shape
    torch.Size([2, 8])
    """

    def __init__(self, dim: int, *, scale: float = 1.0, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"SinusoidalTimeEmbedding: dim must be even, got {dim}")
        self.dim, self.scale = dim, float(scale)
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = (t.float() * self.scale).unsqueeze(-1) * self.freqs  # (*B, dim/2)
        return torch.cat([args.sin(), args.cos()], dim=-1)  # (*B, dim)


class DenoisingMLP(nn.Module):
    """Time- and observation-conditioned residual MLP: ``(x [*B, F], t [*B], cond [*B, C]) -> [*B, F]``.

    As in DPPO's ``DiffusionMLP``: the time goes through a sinusoidal embedding and a small MLP,
    is concatenated with the condition and the noisy input, and the result feeds a
    :class:`ResidualMLP`.

    Args:
        action_size: F, the flattened chunk size ``H * A``.
        cond_dim: C, the (normalized, flattened) observation size.
        width: the residual MLP's hidden width (default 256).
        num_blocks: the residual MLP's number of blocks (default 3).
        activation: the activation class of the residual MLP and of the time MLP (default :class:`Mish`).
        linear: the linear layer class of both MLPs (default :class:`Linear`).
        time_dim: size of the time embedding (default 32).
        time_scale: see :class:`SinusoidalTimeEmbedding` (1 for diffusion steps, 1000 for flow times).

    >>> DenoisingMLP(4, 3, width=8, num_blocks=1)(torch.zeros(2, 4), torch.zeros(2), torch.zeros(2, 3)).shape
    torch.Size([2, 4])
    """

    def __init__(
        self,
        action_size: int,
        cond_dim: int,
        *,
        width: int = 256,
        num_blocks: int = 3,
        time_dim: int = 32,
        time_scale: float = 1.0,
        activation: type[nn.Module] = Mish,
        linear: type[nn.Linear] = Linear,
    ) -> None:
        super().__init__()
        self.action_size, self.cond_dim = action_size, cond_dim
        self.time_embedding = nn.Sequential(
            SinusoidalTimeEmbedding(time_dim, scale=time_scale),
            linear(time_dim, 2 * time_dim),
            activation(),
            linear(2 * time_dim, time_dim),
        )
        self.net = ResidualMLP(action_size + time_dim + cond_dim, action_size, width=width, num_blocks=num_blocks,
                               activation=activation, linear=linear)  # fmt: skip

    def embed_time(self, t: torch.Tensor) -> torch.Tensor:
        """``[*T] -> [*T, time_dim]``: precompute the time features of a sampler's fixed timesteps once."""
        return self.time_embedding(t)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, *, time_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``t``: ``[*B]`` or a scalar shared by the batch (embedded once, then broadcast).

        ``time_features`` (``[time_dim]`` or ``[*B, time_dim]``, from :meth:`embed_time`) skips the embedding.
        """
        if time_features is not None:
            temb = time_features.expand(*x.shape[:-1], time_features.shape[-1])  # (*B, time_dim)
        elif t.ndim == 0:
            temb = self.time_embedding(t.reshape(1))[0]  # (time_dim,)
            temb = temb.expand(*x.shape[:-1], temb.shape[-1])  # (*B, time_dim)
        else:
            temb = self.time_embedding(t.expand(x.shape[:-1]))  # (*B, time_dim)
        return self.net(torch.cat([x, temb, cond], dim=-1))  # input (*B, F + time_dim + C)
