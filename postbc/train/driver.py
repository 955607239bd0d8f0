"""One driver for every finetuning algorithm: the env-step budget, the evaluation schedule, checkpoints, logs.

An algorithm (DSRL-SAC, DSRL-NA, SAC from scratch, Best-of-N, DPPO) is a :class:`Finetuner`: it owns
its TorchRL pieces (collector, loss, optimizers, replay buffer) and its update structure, and answers
four questions: *collect* one batch, *train* on it, which policy to *evaluate*, and what its *state*
is. :func:`run_finetuning` owns what they share:

* **the budget in base-env steps**, the sum of ``("next", "executed_steps")`` over the collected chunk
  transitions (never the collector's frame count, which counts decisions on a chunk env);
* **one evaluation schedule** (a :class:`~postbc.train.FinetuneSchedule`, every finetuner's
  ``schedule=``): the pretrained policy at env step 0 (every algorithm's
  :meth:`Finetuner.evaluation_policy` with ``pretrained=True``, sampled), then after the first batch
  that reaches each multiple of ``eval_every``, and at the end of the budget; every point runs
  :func:`postbc.evaluate.evaluate` on the same held-out env with the same seed;
* **atomic checkpoints and bit-exact resume**: a checkpoint is written right after a collection and
  before the update on it; it holds the algorithm's state, the driver's counters and curve, the RNG
  states, and the collected batch itself ("pending"), which a resumed run trains on first. Only the
  live env (its episode in progress) is not saved, so a resumed run continues from fresh episodes;
* **logs and progress**: window means of the update statistics (``"train/<name>"``, every
  ``log_every`` env steps and at each evaluation), the evaluations (``"eval/success_rate"``,
  ``"eval/mean_return"``), the success rate of the episodes that ended in training
  (``"train/success_rate"``), all against env steps; a tqdm bar over env steps;
* ``stop_after``: return once this many env steps are collected (a preempted job); the same call
  again resumes.

Why not :class:`torchrl.trainers.Trainer`: its budget and schedule count ``collected_frames``
(``batch.numel()`` times a constant ``frame_skip``), i.e. decisions on a chunk env, where an episode's
last chunk executes fewer steps than ``h``; its updates per batch are a constant
``optim_steps_per_batch``, while DSRL pays ``utd_ratio`` updates per *env step* and fits its critics
alone at the end of the warm-up, Best-of-N pre-fits its critic once after the base rounds and DPPO
runs epochs of minibatches on an on-policy batch (no replay buffer); and its checkpoint does not carry
the collected-but-untrained batch that makes a resume bit-exact. The pieces inside each algorithm are
TorchRL's (``Collector``, ``SACLoss``/``IQLLoss``/``ClipPPOLoss``, ``SoftUpdate``, replay buffers,
``OfflineToOnlineReplayBuffer``, loggers).

Example (a Finetuner that only counts; real ones are in ``finetune_dsrl``, ``finetune_best_of_n`` and
``finetune_dppo``):

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.envs.utils import RandomPolicy
    >>> from postbc.envs.bandit import ContextualBandit
    >>> class Counting(Finetuner):
    ...     def collect(self):
    ...         return TensorDict({("next", "executed_steps"): torch.full((5, 1), 2)}, batch_size=[5])
    ...     def train(self, batch, env_steps):
    ...         return {"updates": 3, "loss": 1.0}
    ...     def evaluation_policy(self, pretrained):
    ...         return RandomPolicy(ContextualBandit().action_spec)
    >>> schedule = FinetuneSchedule(total_steps=25, eval_every=10, eval_episodes=2, progress=False)
    >>> out = run_finetuning(Counting(), schedule, eval_env=ContextualBandit())
    >>> [p["env_steps"] for p in out["curve"]], out["env_steps"], out["updates"], out["iterations"]
    ([0, 10, 20, 30], 30, 9, 3)
"""

from __future__ import annotations

import logging
import math
import os
import time
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from postbc import keys
from postbc.evaluate import evaluate, keeping_threads
from postbc.train.checkpoint import check_same_run, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.schedule import FinetuneSchedule, resolve_schedule

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "postbc-finetune-2"
# format 1: written before ExecuteChunk ran the transforms appended after it on a chunk that the episode
# ends inside (such a transition's reward was unscaled and its normalized observation / time feature stale);
# the replay buffer and the critics of such a checkpoint carry those transitions, so it never resumes
_PRE_CHUNK_FIX_FORMAT = "postbc-finetune-1"


class Finetuner:
    """One finetuning algorithm's side of :func:`run_finetuning` (see the module docstring).

    Subclasses implement :meth:`collect`, :meth:`train` and :meth:`evaluation_policy`, and
    :meth:`state_dict` / :meth:`load_state_dict` for resuming; :meth:`start`, :meth:`close` and
    :meth:`point_info` are optional.

    Attributes:
        name: the tqdm bar's label.
        eval_action_steps: ``action_steps`` for :func:`~postbc.evaluate.evaluate` (``None``: the
            evaluated policy writes env actions, or evaluate runs whole chunks).
        eval_exploration: the exploration type of the evaluations after the first
            (``ExplorationType.DETERMINISTIC``: the actor's mode; the first point is always sampled).
        device: where the algorithm's modules live (its ``device=`` argument; ``None``: not moved, the CPU
            for fresh modules). The evaluations fork this device's random generator too, so that a point's
            draws on an accelerator leave the training stream as it was.
    """

    name: str = "finetune"
    eval_action_steps: int | None = None
    eval_exploration: ExplorationType = ExplorationType.DETERMINISTIC
    device: torch.device | None = None

    def start(self, env_steps: int) -> None:
        """Called once before the first :meth:`collect` of a call (after a resume: with its env steps)."""

    def collect(self) -> TensorDictBase:
        """One batch of chunk transitions, flat ``(N,)``; not yet stored anywhere (``train`` stores it)."""
        raise NotImplementedError

    def train(self, batch: TensorDictBase, env_steps: int) -> dict[str, float]:
        """Store ``batch`` (if the algorithm keeps data) and run the updates that follow it.

        ``env_steps`` counts the batch. Returns ``{"updates": n, <statistic>: mean over the n updates}``.
        """
        raise NotImplementedError

    def evaluation_policy(self, pretrained: bool):
        """The policy to evaluate: the pretrained one (``pretrained=True``, at env step 0) or the current one."""
        raise NotImplementedError

    def point_info(self, pretrained: bool) -> dict[str, Any]:
        """Extra entries of an evaluation point (e.g. Best-of-N's ``num_samples``)."""
        return {}

    restart_after_checkpoint: bool = False
    """True: the run restarts its collection (:meth:`close`, then :meth:`start`) right after every checkpoint, as a
    resumed process does, so that a resume from any checkpoint is bit-exact (see :meth:`at_episode_boundary`)."""

    def at_episode_boundary(self, batch: TensorDictBase) -> bool:
        """Whether no episode is in progress after ``batch``: checkpoints wait for such a batch (a resumed process
        starts new episodes, so a checkpoint inside one could not be continued exactly). Default: always."""
        return True

    def settings(self) -> dict[str, Any]:
        """The algorithm's settings a resume must keep (UTD, batch size, ...), as JSON-like values; a checkpoint
        records them and a resume under other values is refused (:func:`run_finetuning`)."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        """Called once at the end of a call (shut the collector down, restore the actor's settings)."""


class CollectorFinetuner(Finetuner):
    """A :class:`Finetuner` fed by a TorchRL collector, one batch per iteration (Best-of-N, DPPO).

    ``finetune_best_of_n`` and ``finetune_dppo`` build that collector from their env with
    :func:`finetune_collector` (their old call forms took the caller's).

    ``start`` iterates the collector; ``close`` shuts it down if ``shutdown_collector``, keeping the thread count
    the run started with (:func:`~postbc.evaluate.keeping_threads`: closing a TorchRL batched env raises it).

    ``device`` (not None): the collector must run its policy there (``Collector(env, actor,
    policy_device=device, env_device="cpu")``, built once the actor is on ``device``: TorchRL acts with a
    copy of a policy that lives elsewhere); a ``ValueError`` says so otherwise. :meth:`to_device` moves a
    batch there.
    """

    def __init__(self, collector, *, shutdown_collector: bool = True, device: torch.device | str | None = None) -> None:
        self.collector, self.shutdown_collector = collector, shutdown_collector
        self.iterator = None  # set by start, with the thread count close restores
        self.device = None if device is None else torch.device(device)
        if self.device is not None:
            ran = getattr(collector, "policy_device", None)
            if ran is None or torch.device(ran) != self.device:
                raise ValueError(
                    f"{type(self).__name__}: device={self.device}, but the collector runs its policy on {ran}; build "
                    f"it with Collector(env, actor, ..., policy_device={str(self.device)!r}, env_device='cpu') once "
                    "the actor is on that device"
                )

    def to_device(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` on :attr:`device` (itself when ``device`` is None or it is there already)."""
        return batch if self.device is None or batch.device == self.device else batch.to(self.device)

    def start(self, env_steps: int) -> None:
        self.num_threads = torch.get_num_threads()
        self.iterator = iter(self.collector)

    def close(self) -> None:
        if self.shutdown_collector and self.iterator is not None:
            with keeping_threads(self.num_threads):  # the count the run started with
                self.collector.shutdown()


def finetune_collector(env, policy, frames_per_batch: int, *, seed: int | None = None, device=None):
    """The TorchRL ``Collector`` a collector-fed finetuner builds from its env (Best-of-N, DPPO), endless.

    :func:`~postbc.distributed.make_collector` with the local backend: ``frames_per_batch`` frames per batch,
    TorchRL's meaning (all envs of a batched env together); ``seed``: ``env.set_seed(seed)`` before the first
    reset (``None``: the env stays as it was seeded). On a ``device`` the policy moves there first and the data
    crosses at it (``policy_device=device``; the env stays on its own device), as :class:`CollectorFinetuner`
    requires. The recipe's Best-of-N and DPPO stages go through here.
    """
    from postbc.distributed.collectors import make_collector  # here: as in finetune_dsrl (its Ray side loads lazily)

    if device is not None:
        policy.to(device)
    return make_collector(env, policy, frames_per_batch=int(frames_per_batch), seed=seed, policy_device=device)


def run_on_own_collector(build, collector, schedule: FinetuneSchedule, *, eval_env=None, logger=None) -> dict[str, Any]:
    """Run the collector-fed finetuner ``build(collector)`` on a collector the caller made for it
    (:func:`finetune_collector`): :func:`run_finetuning`'s dict. A build that fails shuts the collector down
    (nothing else owns it); a finetuner that was built shuts it down in its :meth:`~Finetuner.close`."""
    try:
        finetuner = build(collector)
    except BaseException:
        collector.shutdown()
        raise
    return run_finetuning(finetuner, schedule, eval_env=eval_env, logger=logger)


def env_steps_of(batch: TensorDictBase, executed_key: NestedKey = (keys.NEXT, keys.EXECUTED_STEPS)) -> int:
    """Base-env steps in a batch of chunk transitions: ``sum(executed_steps)`` (1 per row without the key)."""
    executed = batch.get(executed_key, None)
    return int(batch.numel()) if executed is None else int(executed.sum())


def ended_episodes(batch: TensorDictBase) -> tuple[int, int]:
    """(episodes that ended in this batch, how many of them succeeded)."""
    nxt = batch.get(keys.NEXT, None)
    if nxt is None or keys.DONE not in nxt.keys():
        return 0, 0
    done = nxt.get(keys.DONE).reshape(-1)  # (N,)
    if keys.SUCCESS not in nxt.keys():
        return int(done.sum()), 0
    return int(done.sum()), int(nxt.get(keys.SUCCESS).reshape(-1)[done].sum())


def per_second(count: float, elapsed: float) -> float:
    """``count / elapsed``, NaN when no time has passed.

    >>> per_second(10, 2.0), math.isnan(per_second(1, 0.0))
    (5.0, True)
    """
    return count / elapsed if elapsed > 0 else math.nan


def next_multiple(x: int, every: int | None) -> int | None:
    """The smallest multiple of ``every`` strictly above ``x`` (None if ``every`` is None).

    >>> next_multiple(0, 10), next_multiple(10, 10), next_multiple(13, 10), next_multiple(3, None)
    (10, 20, 20, None)
    """
    return None if every is None else (x // every + 1) * every


class _Window:
    """Update statistics since the last flush, weighted by their number of updates."""

    def __init__(self, state: dict | None = None) -> None:
        self.reset(state)

    def reset(self, state: dict | None = None) -> None:
        state = state or {}
        self.sums: dict[str, float] = dict(state.get("sums", {}))
        self.counts: dict[str, int] = dict(state.get("counts", {}))
        self.ended, self.succeeded = int(state.get("ended", 0)), int(state.get("succeeded", 0))

    def add(self, stats: dict[str, float], updates: int, ended: tuple[int, int]) -> None:
        for k, v in stats.items() if updates > 0 else ():  # a batch without updates has no statistics
            if v is None or not math.isfinite(float(v)):
                continue
            self.sums[k] = self.sums.get(k, 0.0) + float(v) * updates
            self.counts[k] = self.counts.get(k, 0) + updates
        self.ended += ended[0]
        self.succeeded += ended[1]

    def means(self) -> dict[str, float]:
        out = {f"train/{k}": self.sums[k] / self.counts[k] for k in self.sums}
        if self.ended:
            out["train/success_rate"] = self.succeeded / self.ended
        return out

    def state(self) -> dict:
        return {"sums": self.sums, "counts": self.counts, "ended": self.ended, "succeeded": self.succeeded}


def _check_finite(stats: dict[str, float], state: dict, checkpoint) -> None:
    """Stop on a non-finite loss or gradient norm, before a later checkpoint can store what it broke."""
    bad = {k: v for k, v in stats.items() if k.startswith(("loss", "grad_norm")) and v is not None
           and not math.isfinite(float(v))}  # fmt: skip
    if bad:
        kept = f"; {checkpoint} keeps the state before this batch" if checkpoint is not None else ""
        raise FloatingPointError(f"run_finetuning: non-finite {bad} training on the batch that ended at env step "
                                 f"{state['env_steps']} (after {state['updates']} updates){kept}")


_OTHER_EXPLORATION = {
    ExplorationType.DETERMINISTIC: ExplorationType.RANDOM,
    ExplorationType.MODE: ExplorationType.RANDOM,
    ExplorationType.MEAN: ExplorationType.RANDOM,
    ExplorationType.MEDIAN: ExplorationType.RANDOM,
    ExplorationType.RANDOM: ExplorationType.DETERMINISTIC,
}  # the second actor a point may report beside the curve's own


def run_finetuning(
    finetuner: Finetuner,
    schedule: FinetuneSchedule | None = None,
    *,
    eval_env=None,
    logger=None,
    **schedule_keywords: Any,
) -> dict[str, Any]:
    """Run ``finetuner`` on ``schedule`` (see the module docstring).

    Args:
        finetuner: the algorithm (:class:`Finetuner`).
        schedule: the budget, evaluation points, checkpoints and progress (:class:`FinetuneSchedule`, whose
            fields say how each is used). The checkpoint (``schedule.checkpoint``) is written atomically after the
            collection that reaches each multiple of ``schedule.checkpoint_interval`` env steps, at ``stop_after``,
            and at the end; each waits for the first batch after which no episode is in progress
            (:meth:`Finetuner.at_episode_boundary`), and with :attr:`Finetuner.restart_after_checkpoint` the
            collection restarts after it as a resumed process's does, so that a resume (after ``kill -9`` too)
            continues the run bit for bit. With ``resume`` an existing one is continued; it records the
            evaluation schedule (``eval_every``, ``eval_episodes``, ``eval_seed``, ``checkpoint_every``,
            ``other_actor_episodes``, as intervals) and :meth:`Finetuner.settings`, and a resume under other values
            raises ``ValueError`` naming them. ``total_steps`` may grow (a run extended), never shrink.
            ``stop_after``: with :attr:`Finetuner.restart_after_checkpoint`, the run stops at the schedule's first
            checkpoint from there on (a preempted job's last checkpoint is one of the schedule's); the others
            checkpoint the batch that gets there (not yet trained on). ``other_actor_episodes``: the actor under
            the other exploration type (sampled when ``eval_exploration`` is deterministic, and the reverse),
            recorded under the point's "other_actor".
        eval_env: the held-out env every evaluation runs on (``None``: no evaluation); the evaluation's random
            draws come from torch's generator seeded with ``schedule.eval_seed`` inside ``fork_rng``.
        logger: a TorchRL logger (``log_scalar(name, value, step=env_steps)``).
        **schedule_keywords: deprecated: the schedule's fields as keywords (``total_steps=..., eval_every=...``),
            the form before :class:`FinetuneSchedule`; they warn and build ``FinetuneSchedule(**schedule_keywords)``.

    Returns:
        dict with "curve" (evaluation points: "env_steps", "updates", "success_rate", "success_ci",
        "mean_return", "num_episodes", "successes" and "config_ids" per episode, "wall_time_s", the
        window means of the update statistics since the last point, "train_success_rate" (the episodes that
        ended in training since the last point), and the finetuner's :meth:`~Finetuner.point_info`),
        "final" (the last point or None), "env_steps", "iterations" (batches), "updates", "history"
        (the logged window means, with their "env_steps"), "wall_time_s" (this call), "total_wall_time_s"
        (across resumes), "env_steps_per_s", "updates_per_s", "resumed_from" (env steps or None), "stopped".
    """
    schedule = resolve_schedule("run_finetuning", schedule, schedule_keywords)
    total_steps, eval_every, eval_episodes = schedule.total_steps, schedule.eval_interval, schedule.eval_episodes
    eval_seed, other_actor_episodes, log_every = schedule.eval_seed, schedule.other_actor_episodes, schedule.log_every
    checkpoint, checkpoint_every, resume = schedule.checkpoint, schedule.checkpoint_interval, schedule.resume
    stop_after, progress = schedule.stop_after, schedule.progress

    state: dict[str, Any] = {"env_steps": 0, "iterations": 0, "updates": 0, "curve": [], "history": [],
                             "wall_time_s": 0.0, "window": {}, "point_window": {}, "last_log": 0}  # fmt: skip
    pending, resumed_from = None, None
    # what a resume must keep: the evaluation schedule and the algorithm's settings (the budget may grow)
    run = {"total_steps": int(total_steps), "eval_every": eval_every, "eval_episodes": int(eval_episodes),
           "eval_seed": int(eval_seed), "checkpoint_every": checkpoint_every,
           "other_actor_episodes": int(other_actor_episodes), "finetuner": finetuner.settings()}  # fmt: skip
    if checkpoint is not None and resume and os.path.exists(checkpoint):
        ckpt = load_checkpoint(checkpoint)
        if ckpt.get("format") == _PRE_CHUNK_FIX_FORMAT:
            raise ValueError(f"{checkpoint}: written before the chunk-reward fix (its transitions whose episode "
                             "ended inside a chunk carry an unscaled reward and stale observations); it cannot "
                             "resume: move it away to start over")  # fmt: skip
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            found = ckpt.get("format")
            raise ValueError(f"{checkpoint}: not a finetuning checkpoint of this version (format {found!r}, "
                             f"expected {CHECKPOINT_FORMAT!r}); move it away to start over")  # fmt: skip
        recorded = ckpt.get("run")
        if recorded is not None and recorded.get("total_steps", 0) > total_steps:
            raise ValueError(f"{checkpoint}: written by a run of {recorded['total_steps']} env steps, resumed with "
                             f"total_steps={total_steps}: a resume extends a run, never shortens it; move the "
                             "checkpoint away to start over")  # fmt: skip
        check_same_run(recorded, run, checkpoint, "run_finetuning", ignore=("total_steps",))  # the budget may grow
        finetuner.load_state_dict(ckpt["finetuner"])
        state, pending = ckpt["driver"], ckpt["pending"]
        set_rng_state(ckpt["rng"])
        resumed_from = state["env_steps"]
        log.info("run_finetuning: resumed from %s at env step %d", checkpoint, resumed_from)
    # the evaluation forks the global generators: the CPU's always, the finetuner's accelerator's when it has one
    device = getattr(finetuner, "device", None)
    on_accelerator = device is not None and device.type not in ("cpu", "meta")
    forked = [device] if on_accelerator else []
    forked_type = device.type if on_accelerator else None
    window = _Window(state["window"])  # since the last log
    point_window = _Window(state.get("point_window", {}))  # since the last evaluation point
    t0, wall0 = time.perf_counter(), state["wall_time_s"]
    start_steps, start_updates = state["env_steps"], state["updates"]
    curve, history = state["curve"], state["history"]

    def save(batch) -> None:
        state["wall_time_s"] = wall0 + time.perf_counter() - t0
        state["window"] = window.state()
        state["point_window"] = point_window.state()
        save_checkpoint({"format": CHECKPOINT_FORMAT, "driver": state, "finetuner": finetuner.state_dict(),
                         "pending": batch, "rng": rng_state(), "run": run}, checkpoint)  # fmt: skip

    def flush_logs() -> dict[str, float]:
        means = window.means()
        if means:
            history.append({"env_steps": state["env_steps"], **means})
            if logger is not None:
                for k, v in means.items():
                    logger.log_scalar(k, v, step=state["env_steps"])
        window.reset()
        state["last_log"] = state["env_steps"]
        return means

    def evaluate_with(policy, mode: ExplorationType, episodes: int) -> dict[str, Any]:
        # evaluate runs without gradients itself; its random draws (a sampled policy's noise) come from torch's
        # generator seeded with eval_seed inside fork_rng: every point sees the same draws for the same configs
        # whatever ran before it, and the training stream continues as if no evaluation had run
        with torch.random.fork_rng(devices=forked, device_type=forked_type), set_exploration_type(mode):
            torch.manual_seed(eval_seed)
            return evaluate(policy, eval_env, episodes, seed=eval_seed, action_steps=finetuner.eval_action_steps,
                            progress=False)  # fmt: skip

    def evaluate_now() -> None:
        pretrained = not curve
        means = {} if pretrained else point_window.means()
        if not pretrained:
            flush_logs()
        point_window.reset()
        policy = finetuner.evaluation_policy(pretrained)
        mode = ExplorationType.RANDOM if pretrained else finetuner.eval_exploration
        res = evaluate_with(policy, mode, eval_episodes)
        point = {
            "env_steps": state["env_steps"],
            "updates": state["updates"],
            "success_rate": res["success_rate"],
            "success_ci": tuple(res["success_ci"]),
            "mean_return": res["mean_return"],
            "num_episodes": eval_episodes,
            "successes": [bool(x) for x in res["successes"]],  # per episode, for comparisons paired by config
            "config_ids": [int(c) for c in res["config_ids"]],
            "wall_time_s": wall0 + time.perf_counter() - t0,
            **finetuner.point_info(pretrained),
        }
        if other_actor_episodes and not pretrained:
            other = _OTHER_EXPLORATION[finetuner.eval_exploration]
            res = evaluate_with(policy, other, other_actor_episodes)
            point["other_actor"] = {"exploration": other.value, "success_rate": res["success_rate"],
                                    "success_ci": tuple(res["success_ci"]), "mean_return": res["mean_return"],
                                    "num_episodes": other_actor_episodes,
                                    "successes": [bool(x) for x in res["successes"]],
                                    "config_ids": [int(c) for c in res["config_ids"]]}  # fmt: skip
        for k, v in means.items():  # the update statistics since the last point, never over an evaluation's entry
            name = k.removeprefix("train/")
            point["train_" + name if name in point else name] = v
        curve.append(point)
        if logger is not None:
            for k in ("success_rate", "mean_return"):
                logger.log_scalar(f"eval/{k}", point[k], step=point["env_steps"])
        bar.set_postfix(success=f"{point['success_rate']:.2f}", updates=state["updates"])

    bar = tqdm(total=total_steps, initial=min(state["env_steps"], total_steps), disable=not progress,
               desc=finetuner.name, dynamic_ncols=True)  # fmt: skip
    stopped, stop_inside = False, stop_after is not None and stop_after < total_steps
    owed = False  # a checkpoint (or a stop) is due and waits for the end of the episode in progress
    finetuner.start(state["env_steps"])
    try:
        if eval_env is not None and not curve:
            evaluate_now()
        # a call resumed at or past stop_after returns at once: its checkpoint is where the run stopped
        stopped = stop_inside and resumed_from is not None and state["env_steps"] >= stop_after
        while not stopped and (pending is not None or state["env_steps"] < total_steps):
            if pending is None:
                if stop_inside and checkpoint is None and state["env_steps"] >= stop_after:
                    stopped = True
                    break
                before = state["env_steps"]
                batch = finetuner.collect()
                state["env_steps"] += env_steps_of(batch)
                state["iterations"] += 1
                bar.update(min(state["env_steps"], total_steps) - min(before, total_steps))
                crossed = checkpoint_every is not None and state["env_steps"] >= next_multiple(before, checkpoint_every)
                # a finetuner that restarts after its checkpoints stops at a checkpoint of the schedule (with none:
                # it makes one), as a preempted job's last checkpoint is one of the schedule's, so that the
                # uninterrupted run restarts at the same points; the others checkpoint the batch that reaches it
                stop = stop_inside and state["env_steps"] >= stop_after
                last = state["env_steps"] >= total_steps
                own_stop = not finetuner.restart_after_checkpoint or checkpoint_every is None
                owed = owed or crossed or (stop and own_stop)
                if checkpoint is not None and (owed or last):
                    if last or finetuner.at_episode_boundary(batch):  # else the checkpoint waits for the episode's end
                        save(batch)
                        owed = False
                        if stop:
                            stopped = True
                            break
                        if finetuner.restart_after_checkpoint and not last:  # as a process resuming from it would
                            finetuner.close()
                            finetuner.start(state["env_steps"])
                elif stop and checkpoint is None:
                    stopped = True
                    break
            else:
                batch, pending = pending, None
            stats = dict(finetuner.train(batch, state["env_steps"]))
            updates = int(stats.pop("updates", 0))
            _check_finite(stats, state, checkpoint)
            state["updates"] += updates
            ended = ended_episodes(batch)
            window.add(stats, updates, ended)
            point_window.add(stats, updates, ended)
            if state["env_steps"] - state["last_log"] >= log_every:
                flush_logs()
            last = curve[-1]["env_steps"] if curve else 0
            due = eval_every is not None and state["env_steps"] >= next_multiple(last, eval_every)
            if eval_env is not None and (due or state["env_steps"] >= total_steps):
                evaluate_now()
        if not stopped:
            flush_logs()
            if checkpoint is not None:
                save(None)  # the finished run: a rerun returns at once
    finally:
        bar.close()
        finetuner.close()
    elapsed = time.perf_counter() - t0
    return {
        "curve": curve,
        "final": curve[-1] if curve else None,
        "env_steps": state["env_steps"],
        "iterations": state["iterations"],
        "updates": state["updates"],
        "history": history,
        "wall_time_s": elapsed,
        "total_wall_time_s": wall0 + elapsed,
        "env_steps_per_s": per_second(state["env_steps"] - start_steps, elapsed),
        "updates_per_s": per_second(state["updates"] - start_updates, elapsed),
        "resumed_from": resumed_from,
        "stopped": stopped,
    }
