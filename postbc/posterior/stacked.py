"""The ensemble's stacked network and the PSD square root of its covariance.

:class:`StackedMLP` runs K independent MLPs as one computation (every layer one ``[K, in, out]`` weight
tensor, one batched matmul); :func:`psd_factor` is the factor ``L L^T = Cov`` that
:meth:`~postbc.posterior.ensemble.PosteriorEnsemble.annotate` stores per demo row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


def psd_factor(cov: torch.Tensor, rel_jitter: float = 1e-6) -> torch.Tensor:
    """A square root ``L`` with ``L L^T = Cov`` for a batch of PSD matrices ``[*B, D, D]``.

    Cholesky of ``Cov + eps I`` with ``eps = rel_jitter * trace(Cov) / D`` (+1e-12 so an all-zero
    covariance still factors); rows where it fails fall back to the symmetric square root from
    ``eigh`` (``V diag(sqrt(max(lambda, 0)))``, not triangular, but ``L L^T = Cov`` all the same).

    >>> cov = torch.tensor([[[4.0, 2.0], [2.0, 2.0]], [[1.0, 1.0], [1.0, 1.0]]])  # 2nd is singular
    >>> L = psd_factor(cov)
    >>> torch.allclose(L @ L.mT, cov, atol=1e-4)
    True
    """
    if cov.ndim < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"psd_factor needs square matrices [..., D, D], got shape {tuple(cov.shape)}")
    dim = cov.shape[-1]
    trace = cov.diagonal(dim1=-2, dim2=-1).sum(-1)  # (*B,)
    eps = rel_jitter * trace.clamp_min(0) / dim + 1e-12
    eye = torch.eye(dim, dtype=cov.dtype, device=cov.device)
    chol, info = torch.linalg.cholesky_ex(cov + eps[..., None, None] * eye)
    bad = info != 0
    if bad.any():
        evals, evecs = torch.linalg.eigh(cov[bad])  # (n_bad, D), (n_bad, D, D)
        chol = chol.clone()
        chol[bad] = evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)  # (n_bad, D, D)
    return chol


class StackedMLP(nn.Module):
    """K independent MLPs as one computation: layer i holds ``weight_i [K, in, out]``, ``bias_i [K, 1, out]``.

    ``forward(x)`` takes ``x [M, in]`` (shared by all members) or ``[K, M, in]`` (one batch per member)
    and returns ``[K, M, out]``. Each member is initialised like ``nn.Linear`` (uniform in
    ``+-1/sqrt(fan_in)``), independently. ``group_floats`` bounds one layer's activations per batched
    call (see :meth:`group_size`; ``None``: always all K at once).

    >>> net = StackedMLP(3, 2, num_members=4, hidden_sizes=(8,))
    >>> net(torch.zeros(5, 3)).shape
    torch.Size([4, 5, 2])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        num_members: int,
        hidden_sizes: Sequence[int],
        activation=nn.ReLU,
        group_floats: int | None = 2**17,
    ) -> None:
        super().__init__()
        self.num_members = int(num_members)
        self.group_floats = group_floats
        sizes = [int(in_dim), *[int(h) for h in hidden_sizes], int(out_dim)]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(num_members, i, o)) for i, o in zip(sizes[:-1], sizes[1:])
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.empty(num_members, 1, o)) for o in sizes[1:])
        self.activation = activation()
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        for w, b in zip(self.weights, self.biases):
            bound = 1.0 / math.sqrt(w.shape[1])
            w.copy_(torch.rand(w.shape, generator=generator) * 2 * bound - bound)
            b.copy_(torch.rand(b.shape, generator=generator) * 2 * bound - bound)

    def group_size(self, batch: int, members: int | None = None) -> int:
        """Members per batched call: all K unless one layer's activations ``[K, M, width]`` outgrow the cache.

        At large width x K the element-wise work (ReLU and its backward, bias gradients) of one huge
        ``[K, M, width]`` tensor runs from main memory; groups of ``G`` members with ``G * M * width <=
        group_floats`` keep it in cache (measured ~1.15x over a single call at K=100, width 64 and 512).
        """
        members = self.num_members if members is None else int(members)
        if self.group_floats is None:
            return members
        width = max(w.shape[-1] for w in self.weights)
        return max(1, min(members, self.group_floats // max(1, batch * width)))

    def _mlp(self, x: torch.Tensor, weights, biases) -> torch.Tensor:
        last = len(weights) - 1
        for i, (w, b) in enumerate(zip(weights, biases)):
            if x.ndim == 2:
                x = torch.matmul(x, w) + b  # (M, in) @ (G, in, out) -> (G, M, out)
            else:
                x = torch.baddbmm(b, x, w)  # (G, M, in) @ (G, in, out) + (G, 1, out) -> (G, M, out)
            if i < last:
                x = self.activation(x)
        return x

    def forward(self, x: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        """``[K, M, out]`` for ``x`` ``[M, in]`` or ``[K, M, in]``; with ``members``, only those members (``x`` too)."""
        weights, biases = list(self.weights), list(self.biases)
        if members is not None:
            weights, biases = [w[members] for w in weights], [b[members] for b in biases]  # (K', ...) each
        count = weights[0].shape[0]
        group = self.group_size(x.shape[-2], count)
        if group >= count:
            return self._mlp(x, weights, biases)
        # split (not slice) so that autograd gathers each parameter's gradient with one cat
        ws = [w.split(group) for w in weights]
        bs = [b.split(group) for b in biases]
        xs = x.split(group) if x.ndim == 3 else [x] * len(ws[0])
        outs = [self._mlp(xg, [w[g] for w in ws], [b[g] for b in bs]) for g, xg in enumerate(xs)]
        return torch.cat(outs)  # (K, M, out)
