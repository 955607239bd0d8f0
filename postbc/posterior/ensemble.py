"""A stacked, bootstrapped ensemble of K regressors that estimates the posterior covariance Cov(s).

PostBC (Wagenmaker et al. 2025, appendix C) approximates the posterior over the expert's action at a
state s by K regressors ``f_l(s) -> a``, each fitted on its own bootstrap resample ``D_l`` of the
demos:

    f_l = argmin_f  sum_{(s, a) in D_l} || f(s) - norm(a) ||^2          (normalized action units)
    mean(s) = 1/K sum_l f_l(s)
    Cov(s)  = 1/(K-1) sum_l (f_l(s) - mean(s)) (f_l(s) - mean(s))^T      (unbiased, normalized units)

For action chunks the regressors predict the flattened chunk (``D = H * A``, time-major, through
:mod:`postbc.data.chunks`) and padded entries are masked out of the loss.

The K members are one stacked computation: every layer holds one ``[K, in, out]`` weight tensor and
runs as a single batched matmul (``torch.baddbmm``), never as K Python modules. Adam is elementwise,
so one Adam over the stacked tensors is exactly K independent Adams; the loss is the sum of the
members' mean losses, so each member's gradient is its own. ``benchmarks/ensemble_fit.py`` compares
this against a loop of K ``nn.Module`` instances and against ``torch.func`` vmap stacking.

How long the members train sets the scale of Cov: with a fixed step count, under-trained members
agree (over-confident) and over-trained ones extrapolate apart (over-dispersed). ``fit`` therefore stops
each member by default on the rows its bootstrap left out (``stopping="oob"``: for the trajectory
bootstrap, about a third of the episodes, free validation data), keeping each member's parameters at its
lowest out-of-bag loss, so that the scale no longer depends on the step cap; ``stopping="steps"`` is the
fixed count. :attr:`PosteriorEnsemble.fit_report` (a :class:`FitReport`) and
:meth:`PosteriorEnsemble.calibration` measure the spread against out-of-bag and held-out errors, and
:func:`noise_scale_report` puts ``alpha`` times that spread next to the demonstrator's own scatter.

:meth:`PosteriorEnsemble.annotate` computes, once per demo row, everything
:class:`~postbc.transforms.posterior_noise.PosteriorNoise` needs, so sampling needs neither an
ensemble pass nor a factorization.

This module holds the ensemble itself; its stacked network and PSD factor are in
:mod:`postbc.posterior.stacked`, the per-member stopping rule in :mod:`postbc.posterior.stopping` and the
fit report and calibration numbers in :mod:`postbc.posterior.calibration` (their public names import from
here too).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from tqdm.auto import tqdm

from postbc import keys
from postbc.data.buffers import chunk_demos, episode_ids
from postbc.data.chunks import flatten_chunk, flatten_pad_mask, unflatten_chunk
from postbc.data.demos import check_finite
from postbc.data.normalizer import Normalizer
from postbc.posterior.calibration import (
    CALIBRATION_BAND,
    FIT_FORMAT_VERSION,
    FitReport,
    noise_scale_report,
    spread_ratio,
    spread_sums,
    warn_outside,
)
from postbc.posterior.stacked import StackedMLP, psd_factor
from postbc.posterior.stopping import EarlyStopping, out_of_bag

logger = logging.getLogger(__name__)

COVARIANCES = ("full", "diag")
BOOTSTRAPS = ("trajectory", "transition", "noise")
STOPPINGS = ("oob", "steps")


class PosteriorEnsemble(TensorDictModuleBase):
    """K bootstrapped regressors ``f_l(s) -> a`` whose spread estimates the posterior covariance Cov(s).

    ``Cov(s) = 1/(K-1) sum_l (f_l(s) - mean(s)) (f_l(s) - mean(s))^T`` in normalized action units,
    over the flattened action chunk (``D = action_dim = H * A``); ``covariance="diag"`` keeps only
    its diagonal. With ``gaussian=True`` each member also predicts a variance and is fitted by the
    Gaussian negative log-likelihood; those variances are a fitting device only and are NOT added
    to Cov.

    Args:
        obs_dim: observation size.
        action_dim: regression output size ``D``: A for single actions, ``H * A`` for chunks.
        num_members: K (>= 2). The default 64 leaves each demo state about 23 members that did not see
            its episode (the spread comes from them, ``(1 - 1/E)^E`` of K); at 16 it is about 6. Fit time
            grows about linearly with K on a CPU (``studies/ensemble_calibration.py``: 3.9x from 16 to 64).
        hidden_sizes: hidden widths of every member's MLP (ReLU).
        covariance: "full" (``[*B, D, D]``) or "diag" (``[*B, D]``).
        gaussian: fit a Gaussian NLL head instead of plain MSE.
        normalizer: the shared :class:`~postbc.data.normalizer.Normalizer` (its ``action_dim`` is A,
            and must divide D); ``None`` is the identity.
        obs_key: the observation read (default "observation").
        mean_key: where the posterior mean is written (default "action_mean").
        cov_key: where the posterior covariance is written (default "action_cov").
        device: where the members and the normalizer live (built on the CPU, with the CPU's random draws,
            then moved); ``None``: the CPU. Inference moves the observations here and :meth:`annotate`
            returns its factors on the demos' device.

    Keys: reads "observation" ``[*B, obs_dim]``; writes "action_mean" ``[*B, D]`` (flat, env units)
    and "action_cov" ``[*B, D]`` (diag) or ``[*B, D, D]`` (full), normalized units.

    After :meth:`fit`, :attr:`fit_report` holds a :class:`FitReport` (``None`` before; not part of the
    state dict).

    >>> from tensordict import TensorDict
    >>> ens = PosteriorEnsemble(3, 2, num_members=4, hidden_sizes=(16,))
    >>> demos = TensorDict(observation=torch.randn(20, 3), action=torch.randn(20, 2),
    ...                    episode=torch.arange(20) // 5, batch_size=[20])
    >>> ens = ens.fit(demos, steps=50, batch_size=8, eval_every=10, progress=False, band=None)
    >>> report = ens.fit_report            # early stopped on the episodes each bootstrap left out
    >>> report.stopping, len(report.stop_steps), max(report.stop_steps) <= report.steps_run <= 50
    ('oob', 4, True)
    >>> out = ens(TensorDict(observation=torch.randn(6, 3), batch_size=[6]))
    >>> out["action_mean"].shape, out["action_cov"].shape
    (torch.Size([6, 2]), torch.Size([6, 2, 2]))
    >>> ann = ens.annotate(demos)          # K=4 > D=2: Cholesky factors only, no deviations
    >>> ann["action_chol"].shape, "action_deviations" in ann.keys()
    (torch.Size([20, 2, 2]), False)
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        num_members: int = 64,
        hidden_sizes: Sequence[int] = (256, 256, 256),
        covariance: str = "full",
        gaussian: bool = False,
        normalizer: Normalizer | None = None,
        obs_key: NestedKey = keys.OBSERVATION,
        mean_key: NestedKey = keys.ACTION_MEAN,
        cov_key: NestedKey = keys.ACTION_COV,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if covariance not in COVARIANCES:
            raise ValueError(f"covariance must be one of {COVARIANCES}, got {covariance!r}")
        if num_members < 2:
            raise ValueError(f"num_members must be >= 2 to estimate a covariance, got {num_members}")
        # normalizer=None: identity on observations and on actions of any per-step size A
        self._identity_actions = normalizer is None
        if normalizer is None:
            normalizer = Normalizer.identity(obs_dim, action_dim)
        if normalizer.obs_dim != obs_dim:
            raise ValueError(f"normalizer.obs_dim={normalizer.obs_dim} but obs_dim={obs_dim}")
        if action_dim % normalizer.action_dim:
            raise ValueError(
                f"action_dim={action_dim} (H*A) is not a multiple of normalizer.action_dim={normalizer.action_dim}"
            )
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.num_members = int(num_members)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.covariance, self.gaussian = covariance, bool(gaussian)
        self.normalizer = normalizer
        # H = D / A when the normalizer fixes A; unknown (None) for the identity
        self.horizon = None if self._identity_actions else self.action_dim // normalizer.action_dim
        self.net = StackedMLP(
            obs_dim,
            action_dim * (2 if gaussian else 1),
            num_members=num_members,
            hidden_sizes=self.hidden_sizes,
        )
        self.obs_key, self.mean_key, self.cov_key = obs_key, mean_key, cov_key
        self.in_keys = [obs_key]
        self.out_keys = [mean_key, cov_key]
        self.fit_report: FitReport | None = None  # set by fit
        if device is not None:
            self.to(device)

    # ------------------------------------------------------------------ inference
    def members(self, obs: torch.Tensor) -> torch.Tensor:
        """Member predictions ``[K, *B, D]`` in normalized action units for env-unit ``obs [*B, obs_dim]``."""
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has last dim {obs.shape[-1]}, expected {self.obs_dim}")
        batch = obs.shape[:-1]
        obs = obs.to(device=self.normalizer.obs_center.device, dtype=torch.float32)
        x = self.normalizer.normalize_obs(obs).reshape(-1, self.obs_dim)  # (M, obs_dim)
        out = self.net(x)[..., : self.action_dim]  # (K, M, D)
        return out.reshape(self.num_members, *batch, self.action_dim)  # (K, *B, D)

    def posterior(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Mean ``[*B, D]``, deviations ``[*B, K, D]`` and Cov in normalized units, for ``obs [*B, obs_dim]``.

        ``deviations = (f_l - mean) / sqrt(K-1)`` so that ``Cov = deviations^T deviations``.
        """
        preds = self.members(obs).movedim(0, -2)  # (*B, K, D)
        mean = preds.mean(-2)  # (*B, D)
        dev = (preds - mean.unsqueeze(-2)) / math.sqrt(self.num_members - 1)  # (*B, K, D)
        if self.covariance == "full":
            cov = dev.mT @ dev  # (*B, D, D)
        else:
            cov = dev.square().sum(-2)  # (*B, D)
        return {"mean": mean, "deviations": dev, "cov": cov}

    @property
    def action_normalizer(self) -> Normalizer | None:
        """The normalizer of per-step actions, or ``None`` if it is the identity (``normalizer=None``)."""
        return None if self._identity_actions else self.normalizer

    def _denorm_flat(self, flat: torch.Tensor) -> torch.Tensor:
        if self._identity_actions:
            return flat
        chunk = unflatten_chunk(flat, self.normalizer.action_dim)  # (*B, H, A)
        return flatten_chunk(self.normalizer.denormalize_action(chunk))  # (*B, H*A)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.obs_key, None)
        if obs is None:
            raise KeyError(f"PosteriorEnsemble: no {self.obs_key!r} in tensordict with keys {list(tensordict.keys())}")
        post = self.posterior(obs)
        tensordict.set(self.mean_key, self._denorm_flat(post["mean"]))
        tensordict.set(self.cov_key, post["cov"])
        return tensordict

    @torch.no_grad()
    def annotate(
        self,
        demos: TensorDictBase,
        horizon: int = 1,
        *,
        batch_size: int = 4096,
        store_cov: bool = False,
        chol_key: NestedKey = keys.ACTION_CHOL,
        deviations_key: NestedKey = keys.ACTION_DEVIATIONS,
    ) -> TensorDictBase:
        """Per-row noise factors for :class:`PosteriorNoise`, computed once: a shallow copy of ``demos`` plus

        - full: "action_chol" ``[N, D, D]`` with ``L L^T = Cov(s)`` (:func:`psd_factor`), and, when
          ``K <= D``, "action_deviations" ``[N, K, D]`` (noise ``dev^T z``, ``z ~ N(0, I_K)``, has
          covariance exactly Cov, no jitter, and costs ``K*D`` instead of ``D*D`` per row);
        - diag: "action_chol" ``[N, D]``, the per-dimension std ``sqrt(diag Cov(s))``;
        - ``store_cov=True``: also "action_cov".

        ``horizon`` only checks that ``D == horizon * A``; the factors depend on the observation alone.
        """
        if self.action_dim % horizon or (self.horizon is not None and horizon != self.horizon):
            raise ValueError(
                f"annotate(horizon={horizon}): the ensemble predicts D={self.action_dim}, which is "
                f"{self.horizon or '?'} steps of {self.action_dim // (self.horizon or 1)} action dims"
            )
        obs = demos.get(self.obs_key)
        n = obs.shape[0]
        full = self.covariance == "full"
        use_dev = full and self.num_members <= self.action_dim
        chols, devs, covs = [], [], []
        for start in range(0, n, batch_size):
            post = self.posterior(obs[start : start + batch_size])
            cov = post["cov"]
            chols.append(psd_factor(cov) if full else cov.clamp_min(0).sqrt())
            if use_dev:
                devs.append(post["deviations"])
            if store_cov:
                covs.append(cov)
        out = demos.clone(False)
        device = obs.device  # the factors live with the demos, wherever the ensemble ran
        out.set(chol_key, torch.cat(chols).to(device))  # (N, D, D) or (N, D)
        if use_dev:
            out.set(deviations_key, torch.cat(devs).to(device))  # (N, K, D)
        if store_cov:
            out.set(self.cov_key, torch.cat(covs).to(device))  # (N, D, D) or (N, D)
        return out

    # ------------------------------------------------------------------ training
    def _training_tensors(self, demos: TensorDictBase, horizon: int):
        for key in (self.obs_key, keys.ACTION):
            if key not in demos.keys():
                raise KeyError(f"PosteriorEnsemble.fit: demos have no key {key!r}; keys are {list(demos.keys())}")
        action = demos.get(keys.ACTION)
        a_dim = action.shape[-1] if self._identity_actions else self.normalizer.action_dim
        if action.ndim == 2 and horizon > 1:
            demos = chunk_demos(demos, horizon)
            action = demos.get(keys.ACTION)
        if action.ndim == 2:
            action = action.unsqueeze(1)  # (N, 1, A)
        if action.ndim == 3 and action.shape[1] != horizon:
            raise ValueError(
                f"fit(horizon={horizon}): demo 'action' is already chunked with H={action.shape[1]} "
                f"(shape {tuple(action.shape)}); pass horizon={action.shape[1]}"
            )
        if action.ndim != 3 or action.shape[1] * action.shape[2] != self.action_dim or action.shape[2] != a_dim:
            raise ValueError(
                f"fit(horizon={horizon}): demo 'action' of shape {tuple(demos.get(keys.ACTION).shape)} does not give "
                f"chunks [N, H, A] with H*A = action_dim = {self.action_dim} and A = normalizer.action_dim = {a_dim}"
            )
        n, h = action.shape[:2]
        is_pad = demos.get(keys.ACTION_IS_PAD, None)
        if is_pad is None:
            is_pad = torch.zeros(n, h, dtype=torch.bool)
        device = self.normalizer.obs_center.device
        valid = ~flatten_pad_mask(is_pad.reshape(n, h).bool().to(device), a_dim)  # (N, D)
        obs = self.normalizer.normalize_obs(demos.get(self.obs_key).to(device, torch.float32))  # (N, obs_dim)
        action = action.to(device, torch.float32)
        if not self._identity_actions:
            action = self.normalizer.normalize_action(action)
        target = flatten_chunk(action.float())  # (N, D)
        return demos, obs, target, valid.float()

    def _resample(self, demos: TensorDictBase, n: int, bootstrap: str, gen: torch.Generator):
        """Row indices of each member's resample, padded: ``(rows [K, L], lengths [K])``."""
        k = self.num_members
        if bootstrap == "transition":
            return torch.randint(n, (k, n), generator=gen), torch.full((k,), n)
        if bootstrap == "noise":
            return torch.arange(n).expand(k, n), torch.full((k,), n)
        episode = episode_ids(demos).reshape(n)  # "episode", a collector's traj_ids, or counted from the done flags
        ep_ids, ep_index = torch.unique(episode, return_inverse=True)  # (E,), (N,)
        num_eps = ep_ids.numel()
        rows_of = [torch.nonzero(ep_index == e).flatten() for e in range(num_eps)]
        picks = torch.randint(num_eps, (k, num_eps), generator=gen)  # (K, E) episodes with replacement
        member_rows = [torch.cat([rows_of[e] for e in picks[m].tolist()]) for m in range(k)]
        lengths = torch.tensor([len(r) for r in member_rows])
        rows = torch.zeros(k, int(lengths.max()), dtype=torch.long)
        for m, r in enumerate(member_rows):
            rows[m, : len(r)] = r
        return rows, lengths

    def _member_errors(self, out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Per-entry loss ``[K', M, D]``: squared error, or the Gaussian NLL with ``gaussian=True``."""
        if self.gaussian:
            mu, log_var = out.chunk(2, dim=-1)  # (K', M, D) each
            log_var = log_var.clamp(-10.0, 5.0)
            return 0.5 * (log_var + (mu - y).square() * torch.exp(-log_var))
        return (out - y).square()

    @torch.no_grad()
    def _oob_losses(self, obs, target, valid, eval_rows, eval_mask, share, sharded: bool, chunk: int = 1024):
        """Each share member's mean loss over its out-of-bag rows ``[K']`` (0 where it has none)."""
        rows, mask = eval_rows[share], eval_mask[share]  # (K', L)
        total = torch.zeros(rows.shape[0], device=obs.device)
        count = torch.zeros(rows.shape[0], device=obs.device)
        for start in range(0, rows.shape[1], chunk):
            idx = rows[:, start : start + chunk]  # (K', c)
            weight = valid[idx] * mask[:, start : start + chunk, None]  # (K', c, D)
            out = self.net(obs[idx], members=share if sharded else None)  # (K', c, D or 2D)
            total += (self._member_errors(out, target[idx]) * weight).sum((1, 2))
            count += weight.sum((1, 2))
        return total / count.clamp_min(1.0)

    @torch.enable_grad()
    def fit(
        self,
        demos: TensorDictBase,
        *,
        horizon: int = 1,
        bootstrap: str = "trajectory",
        steps: int = 10_000,
        batch_size: int = 256,
        lr: float = 1e-3,
        seed: int = 0,
        noise_std: float = 0.05,
        progress: bool = True,
        members: tuple[int, int] | None = None,
        stopping: str = "oob",
        eval_every: int = 25,
        patience: int = 20,
        min_delta: float = 0.0,
        eval_rows: int = 2048,
        scatter: float | None = None,
        band: tuple[float, float] | None = CALIBRATION_BAND,
        device: torch.device | str | None = None,
    ) -> PosteriorEnsemble:
        """Re-initialise and fit every member on its own resample of ``demos``; returns ``self``.

        Args:
            demos: flat demo TensorDict [N] ("observation", "action" [N, A] and "episode"), or
                already chunked ("action" [N, H, A], "action_is_pad" [N, H]).
            horizon: chunk length H (``D = H * A``); chunks never cross an episode boundary.
            bootstrap: "trajectory" (episodes with replacement, the default), "transition" (rows with
                replacement) or "noise" (all rows, targets + fixed N(0, noise_std^2) noise per member,
                normalized units; stores a ``[K, N, D]`` tensor).
            steps: Adam steps: the cap with ``stopping="oob"``, the exact count with ``"steps"``.
            batch_size: the minibatch per member.
            lr: the learning rate.
            seed: seeds initialisation, resampling and minibatches.
            noise_std: target noise for ``bootstrap="noise"``.
            progress: show a tqdm bar.
            members: ``(lo, hi)``: fit only members ``lo <= l < hi`` (one rank's share of a sharded fit,
                :func:`postbc.distributed.fit_ensemble_sharded`); every random draw is still made for all K,
                so each fitted member is exactly the member that a fit of all K gives (with ``"oob"`` too:
                each member stops by its own rule; only the fallback of members without out-of-bag
                rows, below, takes its median over the share). The others keep their initialization.
            stopping: "oob" (default): early stopping of each member on the rows its resample left out
                (below); "steps": exactly ``steps`` steps, no validation (the behaviour before
                :data:`FIT_FORMAT_VERSION` 2, bit for bit).
            eval_every: with "oob", every ``eval_every`` steps (and at ``steps``) each member's
                out-of-bag loss is evaluated.
            patience: with "oob", a member stops once ``patience`` evaluations in a row brought no new
                minimum, and the fit ends when every member has stopped.
            min_delta: a new minimum must undercut the old one by this fraction of it to count (and to
                replace the kept parameters).
            eval_rows: at most this many out-of-bag rows per member are evaluated (a fixed random subset).
            scatter: the demonstrator's own action std around its mean (normalized units), if known:
                removed in quadrature from the out-of-bag error of :attr:`fit_report` ``.oob_ratio``.
            band: ``warnings.warn`` when ``oob_ratio`` falls outside ``[lo, hi]``; ``None``: never.
            device: move the ensemble there first (``self.to(device)``) and fit there; the demos may stay on
                the CPU (every random draw is made on the CPU, so a fit draws the same resamples and initial
                weights on any device); ``None``: where the ensemble's parameters are.

        Loss per member: mean over the batch of valid (non-padded) entries of
        ``(f_l(s) - norm(a))^2`` (or the Gaussian NLL if ``gaussian``); the K losses are summed.

        Early stopping (``stopping="oob"``): member ``l``'s validation loss is the same loss over its
        out-of-bag rows (for "trajectory", every row of each episode it did not draw: about
        ``(1 - 1/E)^E``, ~1/3, of the episodes; for "transition" the rows it did not draw, whose episode
        neighbours it did see, so that validation is weaker). All K train as one stacked computation;
        at each evaluation ``torch.where`` over the stacked parameters keeps a copy of every member's
        parameters at its lowest loss so far, and at the end each member gets that copy back. A
        member whose resample holds every episode has no validation data: it keeps its parameters
        at the (lower) median of the other members' stopping steps (its snapshots are held from the
        running median on, which never decreases); when no member has out-of-bag rows
        (``bootstrap="noise"``, one episode) every member runs all ``steps`` steps, with a warning.

        After the fit, :attr:`fit_report` (a :class:`FitReport`) holds the stopping steps and the
        calibration on out-of-bag rows: at row ``i``, the members ``O_i`` that did not see it play the
        part of an ensemble at a new state, and ``oob_ratio = sqrt(sum (a_i - mean_{O_i})^2 /
        sum var_{O_i} (1 + 1/|O_i|))`` over valid entries of rows with ``|O_i| >= 2`` (1 when the
        demonstrated action looks like one more member; > 1 over-confident, < 1 over-dispersed). It is
        computed for both stopping rules; with "oob" it is measured on the data that chose the stopping
        steps, so check a fresh set with :meth:`calibration` too.
        """
        if bootstrap not in BOOTSTRAPS:
            raise ValueError(f"bootstrap must be one of {BOOTSTRAPS}, got {bootstrap!r}")
        if stopping not in STOPPINGS:
            raise ValueError(f"stopping must be one of {STOPPINGS}, got {stopping!r}")
        if steps < 1 or batch_size < 1 or not lr > 0:
            raise ValueError(
                f"PosteriorEnsemble.fit: steps, batch_size and lr must be > 0, got {steps}, {batch_size}, {lr}"
            )
        if not lr < math.inf:
            raise ValueError(f"PosteriorEnsemble.fit: lr must be a finite number > 0, got {lr}")
        if eval_every < 1 or patience < 1 or eval_rows < 1 or not 0 <= min_delta < 1:
            raise ValueError(
                f"PosteriorEnsemble.fit: eval_every, patience and eval_rows must be >= 1 and 0 <= min_delta < 1, "
                f"got {eval_every}, {patience}, {eval_rows}, {min_delta}"
            )
        if demos.batch_size.numel() == 0:  # (TensorDict.numel() of an empty batch is 1)
            raise ValueError(f"PosteriorEnsemble.fit: the demos have no rows (batch size {tuple(demos.batch_size)})")
        check_finite(demos.select(keys.OBSERVATION, keys.ACTION, strict=False), "PosteriorEnsemble.fit")
        if device is not None:
            self.to(device)
        gen = torch.Generator().manual_seed(int(seed))
        self.net.reset_parameters(gen)
        device = self.net.weights[0].device
        demos, obs, target, valid = self._training_tensors(demos, horizon)
        n = obs.shape[0]
        rows, lengths = self._resample(demos, n, bootstrap, gen)
        k = self.num_members
        lo, hi = (0, k) if members is None else (int(members[0]), int(members[1]))
        if not 0 <= lo < hi <= k:
            raise ValueError(f"PosteriorEnsemble.fit: members={members} is not a range inside [0, K={k}]")
        share, sharded = slice(lo, hi), members is not None
        member_noise = None
        if bootstrap == "noise":
            member_noise = (torch.randn(k, n, self.action_dim, generator=gen) * noise_std).to(device)  # (K, N, D)
        oob = out_of_bag(rows, lengths, n)  # (K, N) on the CPU
        obs, target, valid = obs.to(device), target.to(device), valid.to(device)
        rows, lengths = rows.to(device), lengths.to(device)
        member = torch.arange(lo, hi, device=device).unsqueeze(1)  # (K', 1) the members fitted here
        optim = torch.optim.Adam(self.net.parameters(), lr=lr, fused=True)  # one fused kernel for all K
        early = stopping == "oob"
        track = EarlyStopping(self, oob, share, eval_rows, seed, patience, min_delta, device) if early else None
        steps_run = steps
        self.train()
        bar = tqdm(range(steps), desc="ensemble fit", disable=not progress, leave=False)
        for step in bar:
            pos = (torch.rand(k, batch_size, generator=gen).to(device) * lengths.unsqueeze(1)).long()  # (K, B)
            idx = rows.gather(1, pos)[share]  # (K', B): drawn for all K, kept for this share
            y = target[idx]  # (K', B, D)
            if member_noise is not None:
                y = y + member_noise[member, idx]  # (K', B, D)
            mask = valid[idx]  # (K', B, D)
            out = self.net(obs[idx], members=share if sharded else None)  # (K', B, D or 2D)
            err = self._member_errors(out, y)
            loss_per_member = (err * mask).sum((1, 2)) / mask.sum((1, 2)).clamp_min(1.0)  # (K',)
            loss = loss_per_member.sum()
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"PosteriorEnsemble.fit: non-finite loss at step {step} (members {loss_per_member.tolist()})"
                )
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            done = step + 1
            if early and track.tracking and (done % eval_every == 0 or done == steps):
                val = self._oob_losses(obs, target, valid, track.rows, track.mask, share, sharded)  # (K',)
                if track.update(val, done):
                    steps_run = done
                    break
            if progress:
                postfix = {"loss": loss.item() / (hi - lo)}
                if early:
                    postfix["active"] = int(track.active.sum())
                bar.set_postfix(postfix, refresh=False)
        bar.close()
        self.eval()
        stop_steps = torch.zeros(k, dtype=torch.long)
        stop_steps[share] = steps_run
        oob_loss = torch.full((k,), float("nan"))
        if early:
            track.restore(stop_steps, oob_loss, steps_run)
        self.fit_report = self._report(
            obs, target, valid, oob.to(device), share, sharded, stopping=stopping, bootstrap=bootstrap,
            steps=steps, steps_run=steps_run, stop_steps=stop_steps, oob_loss=oob_loss, scatter=scatter,
        )  # fmt: skip
        logger.info(
            "PosteriorEnsemble.fit: %d steps (%s), final mean member loss %.4g, out-of-bag error/std %.3g, "
            "demo-state median std %.3g", steps_run, stopping, loss.item() / (hi - lo),
            self.fit_report.oob_ratio, self.fit_report.demo_std_median,
        )  # fmt: skip
        if band is not None:
            warn_outside(self.fit_report.oob_ratio, band, "out-of-bag")
        return self

    def _report(self, obs, target, valid, oob, share, sharded, *, stopping, bootstrap, steps, steps_run, stop_steps,
                oob_loss, scatter) -> FitReport:  # fmt: skip
        sums = spread_sums(self.net, self.action_dim, obs, target, valid, oob, share, sharded)
        no_oob = (~oob[share].any(1)).nonzero().flatten() + share.start
        return FitReport(
            stopping=stopping,
            bootstrap=bootstrap,
            max_steps=int(steps),
            steps_run=int(steps_run),
            stop_steps=stop_steps.tolist(),
            oob_loss=oob_loss.tolist(),
            no_oob_members=no_oob.tolist(),
            oob_ratio=spread_ratio(sums, scatter),
            oob_rows=int(sums["rows"]),
            demo_std_median=float(sums["std"].median()),
            scatter=None if scatter is None else float(scatter),
        )

    @torch.no_grad()
    def calibration(
        self,
        demos: TensorDictBase,
        *,
        horizon: int = 1,
        scatter: float | None = None,
        band: tuple[float, float] | None = CALIBRATION_BAND,
    ) -> dict[str, float]:
        """Held-out calibration on ``demos`` that no member saw (nor chose a stopping step or a rescaling).

        Returns "ratio": ``sqrt(sum (a - mean)^2 / sum var (1 + 1/K))`` over valid entries (the error of
        the ensemble mean against the held-out action over the predictive std of one more member;
        1: calibrated, > 1: over-confident, < 1: over-dispersed), with ``scatter^2`` per entry removed
        from the squared error when the demonstrator's own std (normalized units) is known, or pass its
        mean actions as "action"; "median_std": the median over rows of ``sqrt(mean_d Cov_dd(s))``
        (normalized units); "rows". ``warnings.warn`` when the ratio is outside ``band``.

        >>> from tensordict import TensorDict
        >>> ens = PosteriorEnsemble(1, 1, num_members=4, hidden_sizes=(8,))
        >>> demos = TensorDict(observation=torch.randn(40, 1), action=torch.randn(40, 1),
        ...                    episode=torch.arange(40) // 4, batch_size=[40])
        >>> ens = ens.fit(demos, steps=20, progress=False, band=None)
        >>> sorted(ens.calibration(demos, band=None))
        ['median_std', 'ratio', 'rows']
        """
        _, obs, target, valid = self._training_tensors(demos, horizon)
        device = self.net.weights[0].device
        obs, target, valid = obs.to(device), target.to(device), valid.to(device)
        held_out = torch.ones(self.num_members, obs.shape[0], dtype=torch.bool, device=device)
        sums = spread_sums(self.net, self.action_dim, obs, target, valid, held_out, slice(0, self.num_members), False)
        out = {"ratio": spread_ratio(sums, scatter), "median_std": float(sums["std"].median()), "rows": sums["rows"]}
        if band is not None:
            warn_outside(out["ratio"], band, "held-out")
        return out

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, num_members={self.num_members}, "
            f"hidden_sizes={self.hidden_sizes}, covariance={self.covariance!r}, gaussian={self.gaussian}"
        )


__all__ = [
    "BOOTSTRAPS",
    "CALIBRATION_BAND",
    "COVARIANCES",
    "FIT_FORMAT_VERSION",
    "STOPPINGS",
    "FitReport",
    "PosteriorEnsemble",
    "StackedMLP",
    "noise_scale_report",
    "psd_factor",
]
