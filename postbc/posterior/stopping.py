"""The ensemble's per-member stopping rule: out-of-bag rows of each bootstrap resample, and early stopping on them.

:func:`out_of_bag` marks the rows each member's resample left out (its free validation data),
:func:`oob_eval_rows` picks the fixed subset of them evaluated, and :class:`EarlyStopping` keeps every
member's parameters at its lowest out-of-bag loss during one stacked
:meth:`~postbc.posterior.ensemble.PosteriorEnsemble.fit` with ``stopping="oob"``.
"""

from __future__ import annotations

import math
import warnings

import torch


def out_of_bag(rows: torch.Tensor, lengths: torch.Tensor, n: int) -> torch.Tensor:
    """``[K, N]`` True where row ``i`` is not in member ``l``'s resample (its free validation data)."""
    k = rows.shape[0]
    drawn = torch.arange(rows.shape[1]).unsqueeze(0) < lengths.unsqueeze(1)  # (K, L)
    in_bag = torch.zeros(k, n, dtype=torch.bool)
    in_bag[torch.arange(k).unsqueeze(1).expand_as(rows)[drawn], rows[drawn]] = True
    return ~in_bag


def oob_eval_rows(oob: torch.Tensor, cap: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each member's out-of-bag rows, at most ``cap`` (a fixed random subset), padded ``[K, L]``, and a mask.

    The subset is drawn from its own generator so the training draws are those of ``stopping="steps"``.
    """
    gen = torch.Generator().manual_seed(int(seed) + 0x5EED)
    per_member = []
    for m in range(oob.shape[0]):
        r = torch.nonzero(oob[m]).flatten()
        if r.numel() > cap:
            r = r[torch.randperm(r.numel(), generator=gen)[:cap]].sort().values
        per_member.append(r)
    width = max(1, max(r.numel() for r in per_member))
    rows = torch.zeros(oob.shape[0], width, dtype=torch.long)
    mask = torch.zeros(oob.shape[0], width, dtype=torch.bool)
    for m, r in enumerate(per_member):
        rows[m, : r.numel()], mask[m, : r.numel()] = r, True
    return rows, mask


class EarlyStopping:
    """Per-member best-checkpoint bookkeeping of one stacked fit with ``stopping="oob"`` (see ``fit``).

    Holds, for the members of ``share``: their out-of-bag evaluation rows, the lowest loss so far, its
    step, the evaluations since, whether each is still tracked, and a copy of the parameters at that
    lowest loss (updated by ``torch.where`` over the stacked tensors); for members without out-of-bag
    rows, snapshots from the running median of the others' stopping steps on.
    """

    def __init__(self, ens, oob: torch.Tensor, share: slice, eval_rows: int, seed: int, patience: int,
                 min_delta: float, device):  # fmt: skip
        rows, mask = oob_eval_rows(oob, eval_rows, seed)
        self.rows, self.mask = rows.to(device), mask.to(device)  # (K, L)
        self.share, self.patience, self.min_delta = share, int(patience), float(min_delta)
        self.members = torch.arange(share.start, share.stop, device=device)  # (K',) global indices
        self.has_oob = self.mask[share].any(1)  # (K',)
        self.active = self.has_oob.clone()
        count = self.members.numel()
        self.best_loss = torch.full((count,), math.inf, device=device)
        self.best_step = torch.zeros(count, dtype=torch.long, device=device)
        self.since = torch.zeros(count, dtype=torch.long, device=device)
        self.params = list(ens.net.parameters())
        self.best = [p.detach()[share].clone() for p in self.params]  # (K', ...) each
        self.orphans = torch.nonzero(~self.has_oob).flatten()  # share-local indices
        self.tracking = bool(self.has_oob.any())
        self.snapshots: dict[int, list[torch.Tensor]] = {}

    @torch.no_grad()
    def update(self, val: torch.Tensor, step: int) -> bool:
        """Take the evaluation ``val [K']`` at ``step``; True when every tracked member has stopped."""
        if not self.tracking:
            return False
        improved = self.active & (val < self.best_loss * (1 - self.min_delta))  # (K',)
        self.best_loss = torch.where(improved, val, self.best_loss)
        self.best_step = torch.where(improved, step, self.best_step)
        self.since = torch.where(improved, 0, self.since + 1)
        self.active &= self.since < self.patience
        for p, best in zip(self.params, self.best):
            best.copy_(torch.where(improved.view(-1, *[1] * (best.ndim - 1)), p[self.share], best))
        if self.orphans.numel():
            self.snapshots[step] = [p[self.share][self.orphans].clone() for p in self.params]
            floor = int(self.best_step[self.has_oob].median())  # each best step only moves on: so does this
            for old in [s for s in self.snapshots if s < floor]:
                del self.snapshots[old]
        return not bool(self.active.any())

    @torch.no_grad()
    def restore(self, stop_steps: torch.Tensor, oob_loss: torch.Tensor, steps_run: int) -> None:
        """Put every member's chosen parameters back and write its stopping step and loss (``[K]``, CPU)."""
        keep = self.has_oob
        idx = self.members[keep]
        for p, best in zip(self.params, self.best):
            p.index_copy_(0, idx, best[keep])
        stop_steps[idx.cpu()] = self.best_step[keep].cpu()
        oob_loss[idx.cpu()] = self.best_loss[keep].cpu()
        if not self.orphans.numel():
            return
        orphans = self.members[self.orphans]
        if not self.tracking:
            warnings.warn(
                "PosteriorEnsemble.fit(stopping='oob'): no member has out-of-bag rows (bootstrap='noise', or "
                f"every resample holds every episode); every member ran all {steps_run} steps",
                stacklevel=5,  # the caller of fit
            )
            return
        median = int(self.best_step[keep].median())
        for p, snap in zip(self.params, self.snapshots[median]):
            p.index_copy_(0, orphans, snap)
        stop_steps[orphans.cpu()] = median
