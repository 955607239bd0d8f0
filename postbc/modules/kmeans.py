"""k-means with k-means++ initialisation, in torch, seeded (for BeT's action bins).

Math (Lloyd): alternate ``z_i = argmin_k ||x_i - c_k||^2`` and ``c_k = mean{x_i : z_i = k}`` until the
centres move less than ``tol``. k-means++ picks the first centre uniformly and each next one with
probability proportional to ``min_k ||x_i - c_k||^2``. An empty cluster is re-seeded at the point
farthest from its current centre.

>>> import torch
>>> gen = torch.Generator().manual_seed(0)
>>> x = torch.cat([torch.randn(50, 2, generator=gen) * 0.05 + 1, torch.randn(50, 2, generator=gen) * 0.05 - 1])
>>> centers, labels = kmeans(x, 2, seed=0)
>>> sorted(centers[:, 0].round().tolist())
[-1.0, 1.0]
"""

from __future__ import annotations

import torch


def _sq_dist(x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Squared distances ``[N, K]`` between rows of ``x`` [N, D] and ``c`` [K, D]."""
    return torch.cdist(x, c).pow(2)  # (N, K)


def kmeans_plus_plus(x: torch.Tensor, num_clusters: int, generator: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: ``[N, D] -> [K, D]`` centres drawn from the rows of ``x``."""
    n = x.shape[0]
    first = torch.randint(n, (1,), generator=generator, device=x.device)
    centers = [x[first]]  # each (1, D)
    d2 = _sq_dist(x, centers[0]).squeeze(-1)  # (N,)
    for _ in range(1, num_clusters):
        total = d2.sum()
        probs = d2 / total if total > 0 else torch.full_like(d2, 1.0 / n)
        idx = torch.multinomial(probs, 1, generator=generator)
        centers.append(x[idx])
        d2 = torch.minimum(d2, _sq_dist(x, x[idx]).squeeze(-1))  # (N,)
    return torch.cat(centers, 0)  # (K, D)


@torch.no_grad()
def kmeans(
    x: torch.Tensor,
    num_clusters: int,
    *,
    num_iters: int = 100,
    seed: int = 0,
    tol: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cluster the rows of ``x``.

    Args:
        x: ``[N, D]`` points (N >= ``num_clusters``).
        num_clusters: K.
        num_iters: maximum Lloyd iterations.
        seed: seeds a private ``torch.Generator`` (the global RNG is untouched).
        tol: stop when no centre moves more than this (max abs change).

    Returns:
        ``(centers [K, D], labels [N])`` with ``labels[i]`` the nearest centre of ``x[i]``.

    >>> centers, labels = kmeans(torch.tensor([[0.0], [0.1], [5.0], [5.1]]), 2)
    >>> labels[0] == labels[1], labels[0] != labels[2]
    (tensor(True), tensor(True))
    """
    if x.ndim != 2:
        raise ValueError(f"kmeans: x must be [N, D], got shape {tuple(x.shape)}")
    if num_clusters < 1:
        raise ValueError(f"kmeans: num_clusters must be >= 1, got {num_clusters}")
    if x.shape[0] < num_clusters:
        raise ValueError(f"kmeans: {x.shape[0]} points are fewer than num_clusters={num_clusters}")
    if not torch.isfinite(x).all():
        raise ValueError("kmeans: x contains NaN or inf")
    x = x.float()
    generator = torch.Generator(device=x.device).manual_seed(int(seed))
    centers = kmeans_plus_plus(x, num_clusters, generator)  # (K, D)
    for _ in range(num_iters):
        d2 = _sq_dist(x, centers)  # (N, K)
        labels = d2.argmin(-1)  # (N,)
        sums = torch.zeros_like(centers).index_add_(0, labels, x)  # (K, D)
        counts = torch.bincount(labels, minlength=num_clusters).to(x.dtype)  # (K,)
        new = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centers)  # (K, D)
        empty = torch.nonzero(counts == 0).flatten()
        if empty.numel():
            far = d2.gather(1, labels[:, None]).squeeze(-1).topk(empty.numel()).indices  # (E,)
            new[empty] = x[far]
        shift = (new - centers).abs().max()
        centers = new
        if shift <= tol:
            break
    labels = _sq_dist(x, centers).argmin(-1)  # (N,)
    return centers, labels
