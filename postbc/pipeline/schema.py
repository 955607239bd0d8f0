"""The recipe's config schema: one typed dataclass per group, with its defaults, a doc per field and its checks.

The schema is the doc of record of every key (LeRobot's ``configuration_*.py`` style): each field has a
default (the values of ``recipes/configs/metaworld.yaml``, which is the preset of those values), a one-line
doc (``field(metadata={"doc": ...})``, :func:`~postbc.pipeline.fields.doc`; all of them: :func:`docs`),
``Literal[...]`` for the switches, and every group
checks its ranges in ``__post_init__``, each message naming the full key
(``finetune.best_of_n.expectile: need a value in (0.0, 1.0), got 1.5``); the checks across groups (the
methods against the families, the chunk against the horizon) are in :class:`RecipeConfig`'s.

OmegaConf does not read ``Literal``: :func:`typed_config` merges a composed config onto an OmegaConf view
of the schema (the same fields, switches as ``str``), so a value of the wrong type (``demos.num=abc``) or a
key the recipe does not know (``demos.nmu=3``) fails with the key named, and :func:`build` makes the
dataclasses from it, which runs every check. :func:`postbc.pipeline.config_checks.check_config` does both,
before any work.

Renamed keys (:data:`RENAMED`) keep working: the YAML holds them as ``null``, and a value given to one moves
to its new key(s) with a ``DeprecationWarning``.

Example:
    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.load("recipes/configs/metaworld.yaml")
    >>> cfg.pop("hydra")
    {'run': {'dir': '${run_dir}/hydra'}}
    >>> typed_config(cfg).policy.horizon
    4
    >>> build(typed_config(cfg)).finetune.best_of_n.expectile
    0.7
    >>> docs()["finetune.best_of_n.expectile"]
    'IQL expectile tau (PostBC: 0.5-0.9)'
    >>> cfg.demos.num = "abc"
    >>> typed_config(cfg)
    Traceback (most recent call last):
    ...
    ValueError: demos.num: Value 'abc' of type 'str' could not be converted to Integer
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from dataclasses import dataclass, fields, is_dataclass
from typing import Any, ClassVar, Literal, Optional, Union, get_args, get_origin

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from postbc.pipeline.fields import _hints, at_least, doc, finite, group, inside, switches

PretrainMethod = Literal["bc", "sigma_bc", "postbc", "scratch"]  # scratch: no pretraining (finetune.method=sac)
FinetuneMethod = Literal["dsrl", "dsrl_na", "dppo", "best_of_n", "filtered_bc", "sac", "none"]  # sac: from scratch
Family = Literal["diffusion", "flow"]
TimeLimit = Literal["terminal", "bootstrap"]
# the episode length the benchmarks' envs end on themselves (Meta-World's 500 steps): below it the recipe cuts
# the episode with its own step counter (``episode_steps``)
EPISODE_LIMIT = 500


# ---- the groups -----------------------------------------------------------------------------------------------


@dataclass
class EnvConfig:
    KEY: ClassVar[str] = "env."
    task: str = doc("push-v3", "Meta-World v3 task name (metaworld/<task>), or any full env name (robosuite/lift)")
    max_episode_steps: int = doc(150, "episode cut (Meta-World's own limit is 500; the push expert needs ~60-70 steps)")
    reward: Literal["sparse", "dense"] = doc(
        "sparse", "finetuning reward: sparse (success - 1 per step, as in PostBC/DSRL) or dense (MW v2 / 10)")
    gamma: float = doc(0.9975, "per-base-step discount: 0.9975**4 = 0.99 per 4-step chunk decision, DSRL's discount "
                               "per decision (ajwagen/dsrl)")  # fmt: skip

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "max_episode_steps")
        inside(self, "gamma", 0.0, 1.0, low_ok=False, high_ok=True)


@dataclass
class DemosConfig:
    KEY: ClassVar[str] = "demos."
    num: int = doc(5, 'successful expert demonstrations (from the "demo" config pool)')
    noise_std: float = doc(0.1, "std of the Gaussian noise added to the scripted expert's actions")
    only_success: bool = doc(True, "keep successful episodes only")
    source: Optional[str] = doc(  # noqa: UP045 (OmegaConf reads typing.Optional, not `X | None`)
        None, "a demo file or folder to learn from instead of the scripted expert (robomimic .hdf5, LeRobot or "
              "Minari folder, postbc demo folder); env.task is then the env that finetunes and evaluates, and each "
              "seed draws demos.num of its episodes")  # fmt: skip
    format: Literal["auto", "robomimic", "lerobot", "minari", "postbc"] = doc(
        "auto", "auto (from what the source is) | robomimic | lerobot | minari | postbc")
    observation_keys: Optional[list[str]] = doc(  # noqa: UP045
        None, "the file's observation keys concatenated into \"observation\", in order (null: the reader's default)")
    filter_key: Optional[str] = doc(  # noqa: UP045
        None, "robomimic: read only the demos of mask/<filter_key> (e.g. train, or MH's better / okay / worse)")

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "num")
        finite(self, "noise_std")


@dataclass
class PolicyConfig:
    KEY: ClassVar[str] = "policy."
    family: Family = doc("diffusion", "diffusion (DDIM, epsilon prediction) or flow (rectified flow, Euler)")
    horizon: int = doc(4, "action chunk length H")
    action_steps: int = doc(4, "actions executed per chunk decision h (<= H)")
    width: int = doc(256, "residual-MLP width")
    num_blocks: int = doc(3, "residual blocks")
    num_inference_steps: int = doc(8, "DDIM steps (diffusion) / Euler steps (flow)")

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "horizon", "action_steps", "width", "num_blocks", "num_inference_steps")
        if self.action_steps > self.horizon:
            raise ValueError(f"policy.action_steps ({self.action_steps}) must be <= policy.horizon "
                             f"({self.horizon}): a chunk cannot execute more actions than it holds")  # fmt: skip


@dataclass
class PosteriorConfig:
    KEY: ClassVar[str] = "posterior."
    num_members: int = doc(64, "ensemble size K (paper: 100 on Robomimic; 64: the PostBC-calibrated study's choice)")
    hidden_sizes: list[int] = doc([128, 128], "hidden widths of each member")
    covariance: Literal["full", "diag"] = doc("full", "full or diag covariance over the flattened, normalized chunk")
    bootstrap: Literal["trajectory", "transition", "noise"] = doc(
        "trajectory", "trajectory | transition | noise resampling of the demos")
    stopping: Literal["steps", "oob"] = doc(
        "oob", "steps: every member trains `steps` Adam steps; oob: each member keeps its parameters at its lowest "
                 "out-of-bag loss, at most `steps` (default: the scale does not depend on the step cap)")  # fmt: skip
    steps: int = doc(2000, "Adam steps of the ensemble fit (the maximum with stopping=oob)")
    batch_size: int = doc(256, "minibatch per member")
    lr: float = doc(0.001, "Adam learning rate of the ensemble fit")
    alpha: float = doc(1.0, "PostBC noise scale (paper: 0.25-1 on Robomimic)")
    beta: float = doc(0.5, "share of samples whose target is noised (the paper's mixture: the clean target with "
                           "probability 1 - beta); 1: every sample; 0.5: the calibrated study's choice")  # fmt: skip

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "num_members", "steps", "batch_size")
        for i, width in enumerate(self.hidden_sizes):
            if width < 1:
                raise ValueError(f"posterior.hidden_sizes[{i}]: need an integer >= 1, got {width!r}")
        finite(self, "lr", positive=True)
        finite(self, "alpha")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"posterior.beta: need a share in [0, 1], got {self.beta!r}")


@dataclass
class PretrainConfig:
    KEY: ClassVar[str] = "pretrain."
    method: Union[PretrainMethod, list[PretrainMethod]] = doc(  # noqa: UP007
        ["bc", "sigma_bc", "postbc"], "one of bc | sigma_bc | postbc, or a list (all on the same demos); scratch: "
                                      "none (finetune.method=sac)")  # fmt: skip
    sigma: float = doc(0.1, "sigma-BC isotropic noise std, normalized units (paper sweeps 0.025-0.1)")
    steps: int = doc(3000, "optimizer updates (train every method to convergence on its data)")
    batch_size: int = doc(256, "minibatch of chunks")
    lr: float = doc(0.0003, "AdamW peak learning rate of pretraining (warm-up + cosine)")
    checkpoint_every: int = doc(500, "pretraining checkpoint period (resume inside the stage)")
    obs_noise_std: Union[float, list[float]] = doc(  # noqa: UP007
        0.0, "Gaussian noise on the conditioning observation of every pretraining sample, env units, one float or one "
             "per observation entry (Gaussian smoothing, Block et al. 2023: run the policy with the same std, "
             "postbc.transforms.smoothing_pair); 0: none")  # fmt: skip

    def __post_init__(self):
        if isinstance(self.method, list) and not self.method:
            raise ValueError("pretrain.method: empty list; give at least one of " + str(get_args(PretrainMethod)))
        switches(self)
        at_least(self, 1, "steps", "batch_size", "checkpoint_every")
        finite(self, "sigma")
        finite(self, "lr", positive=True)
        stds = self.obs_noise_std if isinstance(self.obs_noise_std, list) else [self.obs_noise_std]
        if not all(isinstance(v, int | float) and v >= 0 for v in stds):  # NaN fails too
            raise ValueError(f"pretrain.obs_noise_std: every std must be >= 0, got {self.obs_noise_std}")


@dataclass
class BestOfNConfig:
    KEY: ClassVar[str] = "finetune.best_of_n."
    num_samples: int = doc(16, "N chunks sampled per decision, the critic's argmax executed (fixed before any run)")
    expectile: float = doc(0.7, "IQL expectile tau (PostBC: 0.5-0.9)")
    width: int = doc(256, "Q and V MLP width (2 hidden layers)")
    utd_ratio: float = doc(1.0, "critic gradient steps per collected chunk transition")
    num_qvalue_nets: int = doc(2, "Q heads (IQL's clipped double Q); the actor ranks by their aggregate")
    aggregate: Literal["min", "mean", "mean_std"] = doc(
        "min", "min | mean | mean_std: pessimism of the ranking (an argmax picks what the critic overrates)")
    demo_fraction: float = doc(
        0.25, "share of every critic batch drawn from the demos as chunk transitions (0: no demos)")
    base_rounds: int = doc(1, "collection rounds of the base policy (N = 1) before Best-of-N acts")
    prefit_updates: int = doc(2000, "extra critic updates after the base rounds, before the first Best-of-N decision")
    time_limit: TimeLimit = doc(
        "bootstrap", "bootstrap: IQL's target bootstraps through the episode cut (the reported runs); terminal: the "
                     "cut ends it and the critic reads the elapsed share of the episode (DSRL-SAC's semantics); "
                     "docs/studies/best_of_n.md")  # fmt: skip
    lr: float = doc(0.0003, "Adam learning rate of the critics (Q and V)")
    tau: float = doc(0.005, "Polyak rate of the target critic")

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "width", "num_samples", "num_qvalue_nets")
        at_least(self, 0, "base_rounds", "prefit_updates")
        inside(self, "expectile", 0.0, 1.0, low_ok=False)
        inside(self, "utd_ratio", 0.0, low_ok=False)
        inside(self, "demo_fraction", 0.0, 1.0)
        finite(self, "lr", positive=True)
        inside(self, "tau", 0.0, 1.0, low_ok=False, high_ok=True)


@dataclass
class DSRLConfig:
    KEY: ClassVar[str] = "finetune.dsrl."
    hidden: int = doc(256, "critic / actor width (paper: 2048; scaled down for 2 CPU cores)")
    num_layers: int = doc(3, "hidden layers")
    warmup_steps: int = doc(
        5000, "env steps with w ~ N(0, I) (the pretrained policy) before the actor acts; their utd_ratio x "
              "warmup_steps updates run when it ends (DSRL: ~24k on Robomimic)")  # fmt: skip
    utd_ratio: float = doc(0.25, "gradient steps per env step = 1 per 4-step decision (DSRL: 1.25 at width 2048; "
                                 "docs/studies/dsrl_metaworld.md)")  # fmt: skip
    frames_per_batch: int = doc(1, "chunk decisions per collection: collect one, then update (DSRL: train_freq 1)")
    reward_scale: float = doc(0.1, "DSRL-SAC's reward multiplier: chunk rewards -0.4, values in [-40, 0] instead of "
                                   "[-400, 0]")  # fmt: skip
    alpha_init: float = doc(0.005, "SAC temperature at start, in scaled-reward units (make_dsrl_sac: the entropy "
                                   "bonus stays below one decision's reward)")  # fmt: skip
    alpha_lr: float = doc(0.003, "temperature learning rate, 10x the networks' (docs/studies/dsrl_metaworld.md)")
    max_alpha: Optional[float] = doc(  # noqa: UP045
        0.03, "temperature cap (scaled-reward units): bonus <= 0.03 x 6.5 nats ~ 0.2 per decision, half of one "
              "decision's reward; null: none")  # fmt: skip
    tau: float = doc(0.01, "Polyak rate of the target critics (docs/studies/dsrl_metaworld.md)")
    target_entropy: Optional[float] = doc(  # noqa: UP045
        None, "null: DSRL's 0 on the unit box = H*A*log(noise_bound) nats in TorchRL's units")
    normalize_obs: bool = doc(True, "DSRL-SAC and DSRL-NA: actor and critics read the observation in the demos' "
                                    "[-1, 1] units (the policy's normalizer)")  # fmt: skip
    noise_bound: float = doc(1.5, "DSRL action magnitude (noise box)")
    unit_box: bool = doc(True, "DSRL-SAC: the actor acts on [-1, 1] and the noise is noise_bound x its action (DSRL's "
                               "units: the entropy bonus carries no H*A*log(noise_bound) per decision); DSRL-NA always "
                               "acts on the [-b, b] box")  # fmt: skip
    na_demo_fraction: float = doc(
        0.0, "DSRL-NA: share of every batch drawn from the demos as executed chunks (Q^A learns from them); 0: none")
    distill_cache: bool = doc(False, "DSRL-NA: each transition's distillation pair (a noise and its decoded chunk) "
                                     "drawn once when it enters the buffer, not per update (the policy is frozen): "
                                     "cheaper updates, another estimator of the same distillation loss")  # fmt: skip
    mc_prefit_updates: int = doc(
        0, "DSRL-NA: regressions of Q^A on the warm-up's Monte Carlo returns when it ends, then a hard target copy; "
           "0: none (docs/studies/dsrl_metaworld.md, Probe G)")  # fmt: skip
    time_limit: TimeLimit = doc(
        "terminal", "DSRL-SAC and SAC from scratch: the episode cut ends the TD target (DSRL's code treats timeouts as "
                    "terminal) and the actor/critics read the elapsed share of the episode; bootstrap: cuts bootstrap "
                    "(docs/studies/dsrl_metaworld.md)")  # fmt: skip
    collector_backend: Literal["local", "ray"] = doc(
        "local", "DSRL-SAC / DSRL-NA collection: local (one TorchRL Collector here) or ray (TorchRL's RayCollector, "
                 "num_collectors remote collectors of frames_per_batch decisions each, weights sent after every batch; "
                 "postbc.distributed.make_collector)")  # fmt: skip
    num_collectors: int = doc(1, "ray only: remote collectors, one CPU and one env each")
    lr: float = doc(0.0003, "Adam learning rate of the actor and the critics (DSRL-SAC, DSRL-NA, SAC from scratch)")

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "frames_per_batch", "hidden", "num_layers")
        at_least(self, 0, "mc_prefit_updates", "warmup_steps")
        for name in ("utd_ratio", "alpha_init", "alpha_lr", "noise_bound", "reward_scale"):
            inside(self, name, 0.0, low_ok=False)
        inside(self, "tau", 0.0, 1.0, low_ok=False, high_ok=True)
        inside(self, "na_demo_fraction", 0.0, 1.0)
        finite(self, "lr", positive=True)
        if self.max_alpha is not None and not self.max_alpha > 0:
            raise ValueError(f"finetune.dsrl.max_alpha: need a number > 0 or null, got {self.max_alpha!r}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise ValueError(f"finetune.dsrl.target_entropy: need a finite number or null, got {self.target_entropy!r}")
        if self.num_collectors < 1 or (self.collector_backend == "local" and self.num_collectors != 1):
            raise ValueError(f"finetune.dsrl.num_collectors={self.num_collectors}: >= 1, and 1 with "
                             "collector_backend=local")  # fmt: skip


@dataclass
class DPPOConfig:
    KEY: ClassVar[str] = "finetune.dppo."
    finetune_steps: int = doc(4, "K' last denoising steps finetuned")
    num_epochs: int = doc(10, "PPO epochs per batch (irom-lab/dppo: update_epochs 10)")
    minibatch_size: int = doc(50, "PPO minibatch (chunk transitions): 10 x 5 = 50 gradient steps per 250-decision "
                                  "batch, 200 per 1k decisions")  # fmt: skip
    critic_warmup_batches: int = doc(2, "the first batches train V only, so the first policy update sees a fitted "
                                        "critic (irom-lab/dppo: n_critic_warmup_itr 2)")  # fmt: skip
    critic_width: int = doc(256, "V(s) width (2 hidden layers)")
    actor_lr: float = doc(0.00001, "Adam learning rate of the finetuned denoising steps: irom-lab/dppo's robomimic "
                                   "actor_lr 1e-5 (docs/studies/dppo.md)")  # fmt: skip
    critic_lr: float = doc(0.001, "Adam learning rate of V(s): irom-lab/dppo's critic_lr 1e-3")
    reward_scale: float = doc(0.1, "chunk-reward multiplier (irom-lab/dppo scales rewards by a running return std): "
                                   "returns in [-8, 0], not [-78, 0]")  # fmt: skip

    def __post_init__(self):
        at_least(self, 1, "finetune_steps", "num_epochs", "minibatch_size", "critic_width")
        at_least(self, 0, "critic_warmup_batches")
        finite(self, "actor_lr", "critic_lr", "reward_scale", positive=True)


@dataclass
class FilteredBCConfig:
    KEY: ClassVar[str] = "finetune.filtered_bc."
    episodes_per_round: int = doc(20, "sampled episodes per round on the finetuning pool; the successful ones (up to "
                                      "their first success) join the demos")  # fmt: skip
    updates_per_round: int = doc(500, "BC updates after a round with a new success (warm-up + cosine per round, EMA), "
                                      "on demos + kept episodes")  # fmt: skip
    lr: float = doc(0.0001, "AdamW peak learning rate of those updates (a third of pretraining's: the policy starts "
                            "trained)")  # fmt: skip
    exploration_std: float = doc(0.0, "Gaussian noise on every executed action of the rounds (env units, clipped to "
                                      "the box); kept episodes keep the executed actions")  # fmt: skip

    def __post_init__(self):
        at_least(self, 1, "episodes_per_round", "updates_per_round")
        finite(self, "lr", positive=True)
        finite(self, "exploration_std")


@dataclass
class FinetuneConfig:
    KEY: ClassVar[str] = "finetune."
    method: FinetuneMethod = doc(
        "best_of_n", "dsrl | dsrl_na | dppo | best_of_n | filtered_bc | none | sac (from scratch, pretrain.method="
                     "scratch; finetune.dsrl's settings)")  # fmt: skip
    env_steps: int = doc(4000, "finetuning budget in base-env steps (all methods)")
    frames_per_batch: int = doc(250, "chunk decisions per collection round (best_of_n, dppo)")
    best_of_n: BestOfNConfig = group(BestOfNConfig, "Q-ranked Best-of-N (IQL critics)")
    dsrl: DSRLConfig = group(DSRLConfig, "DSRL-SAC, DSRL-NA and SAC from scratch")
    dppo: DPPOConfig = group(DPPOConfig, "DPPO (PPO on the last denoising steps)")
    filtered_bc: FilteredBCConfig = group(FilteredBCConfig, "success-filtered BC")

    def __post_init__(self):
        switches(self)
        at_least(self, 0, "env_steps")
        at_least(self, 1, "frames_per_batch")


@dataclass
class ReplayBufferConfig:
    KEY: ClassVar[str] = "replay_buffer."
    size: int = doc(100000, "finetuning replay capacity (chunk transitions)")
    batch_size: int = doc(256, "finetuning minibatch")

    def __post_init__(self):
        at_least(self, 1, "size", "batch_size")


@dataclass
class EvalConfig:
    KEY: ClassVar[str] = "eval."
    episodes: int = doc(20, "held-out evaluation episodes per curve point")
    split: Literal["eval", "finetune", "demo"] = doc(
        "eval", "config pool of the evaluations: eval (reported runs) or finetune (tuning seeds); demo only with "
                "diagnostic_demo_split")  # fmt: skip
    points: int = doc(4, "evaluation points over the finetuning budget (plus the pretrained policy)")
    other_actor_episodes: int = doc(0, "DSRL-SAC / DSRL-NA: episodes of the sampled actor beside the deterministic one "
                                       "at every point after the first (0: none)")  # fmt: skip
    diagnostic_demo_split: bool = doc(False, "true: allow split=demo (evaluating on the demos' own configurations "
                                             "measures memorization; diagnostics only)")  # fmt: skip

    def __post_init__(self):
        switches(self)
        at_least(self, 1, "episodes", "points")
        at_least(self, 0, "other_actor_episodes")
        if self.split == "demo" and not self.diagnostic_demo_split:
            raise ValueError("eval.split: 'demo' is not one of ('eval', 'finetune'); the demo pool measures "
                             "memorization: eval.diagnostic_demo_split=true means it")  # fmt: skip


@dataclass
class LoggerConfig:
    KEY: ClassVar[str] = "logger."
    backend: Literal["csv", "wandb", "none"] = doc(
        "csv", "csv (torchrl CSVLogger) | wandb (WandbLogger, offline) | none")
    project: str = doc("postbc", "wandb project name")

    def __post_init__(self):
        switches(self)


@dataclass
class OptimConfig:
    KEY: ClassVar[str] = "optim."
    lr: Optional[float] = doc(None, "deprecated: finetune.dsrl.lr and finetune.best_of_n.lr")  # noqa: UP045


@dataclass
class LossConfig:
    KEY: ClassVar[str] = "loss."
    tau_target: Optional[float] = doc(None, "deprecated: finetune.best_of_n.tau")  # noqa: UP045


# old key -> the new keys it sets (the YAML keeps the old keys as null; a value moves, with a DeprecationWarning)
RENAMED = {
    "optim.lr": ("finetune.dsrl.lr", "finetune.best_of_n.lr"),
    "loss.tau_target": ("finetune.best_of_n.tau",),
}
# keys that were removed, with why (a run dir's old config.yaml may still hold them)
REMOVED = {"collector.num_envs": "never read: every finetuning collector runs one env"}
DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?|mps")


@dataclass
class RecipeConfig:
    """The whole config of the recipe (every benchmark: Meta-World, robosuite, Push-T, PointMaze, Fetch)."""

    KEY: ClassVar[str] = ""
    run_dir: str = doc("runs/metaworld/${env.task}_d${demos.num}_n${demos.noise_std}",
                       "outputs of this run (config, commit, seeds, results)")  # fmt: skip
    cache_dir: str = doc("runs/metaworld/cache", "stage cache (demos, ensembles + annotations, pretrained "
                                                 "checkpoints), shared by runs")  # fmt: skip
    resume: bool = doc(False, "true: continue a killed run in run_dir (cached stages + finetuning checkpoints)")
    resume_force: bool = doc(False, "true: resume even though the config differs from the run's config.yaml")
    seeds: list[int] = doc([0, 1, 2], "one run per seed; each seed draws its own demo subset, shared by all methods")
    threads: int = doc(1, "torch.set_num_threads per process (2 shared CPU cores: 1 thread, <= 2 processes)")
    progress: bool = doc(True, "tqdm bars")
    device: str = doc("auto", "where pretraining, the ensemble fit and finetuning run: auto (cuda if available, else "
                              "cpu) | cpu (the runs as before the key existed, bit for bit) | cuda | cuda:N | mps; "
                              "envs stay on the CPU")  # fmt: skip
    env: EnvConfig = group(EnvConfig, "the task and its reward")
    demos: DemosConfig = group(DemosConfig, "the demonstrations (stage 1)")
    policy: PolicyConfig = group(PolicyConfig, "the generative policy")
    posterior: PosteriorConfig = group(PosteriorConfig, "the posterior ensemble of PostBC (stage 2)")
    pretrain: PretrainConfig = group(PretrainConfig, "pretraining (stage 3)")
    finetune: FinetuneConfig = group(FinetuneConfig, "finetuning (stage 4), one group per method")
    replay_buffer: ReplayBufferConfig = group(ReplayBufferConfig, "the finetuning replay buffer")
    eval: EvalConfig = group(EvalConfig, "evaluations")
    logger: LoggerConfig = group(LoggerConfig, "logs")
    optim: OptimConfig = group(OptimConfig, "deprecated (its lr moved to finetune.dsrl.lr, finetune.best_of_n.lr)")
    loss: LossConfig = group(LossConfig, "deprecated group (tau_target moved to finetune.best_of_n.tau)")

    def __post_init__(self):
        if len(self.seeds) == 0:
            raise ValueError(f"seeds: need a non-empty list of integers, got {self.seeds!r}")
        for s in self.seeds:
            if s < 0:
                raise ValueError(f"seeds: every seed must be an integer >= 0, got {s!r}")
        at_least(self, 1, "threads")
        if not DEVICE.fullmatch(self.device):
            raise ValueError(f"device: {self.device!r} is not one of auto, cpu, cuda, cuda:N, mps")
        methods = self.pretrain.method if isinstance(self.pretrain.method, list) else [self.pretrain.method]
        f = self.finetune
        if (f.method == "sac") != (methods == ["scratch"]):
            raise ValueError(f"finetune.method=sac (SAC from scratch) goes with pretrain.method=scratch and only with "
                             f"it; got finetune.method={f.method!r}, pretrain.method={methods}")  # fmt: skip
        if f.method == "dppo" and self.policy.family != "diffusion":
            raise ValueError("finetune.method=dppo needs policy.family=diffusion (a denoising chain)")
        for name in ("dsrl", "best_of_n"):
            if getattr(f, name).time_limit == "terminal" and self.env.max_episode_steps >= EPISODE_LIMIT:
                raise ValueError(f"finetune.{name}.time_limit=terminal needs the recipe's step counter, i.e. "
                                 f"env.max_episode_steps < {EPISODE_LIMIT}, got {self.env.max_episode_steps}")


MetaWorldConfig = RecipeConfig  # deprecated name (the schema serves every benchmark, not only Meta-World)


# ---- OmegaConf's view, building, docs ---------------------------------------------------------------------------


def _omegaconf_type(hint: Any) -> Any:
    """What OmegaConf can type: a ``Literal`` is its words' type, a union of several types ``Any``."""
    if is_dataclass(hint):
        return _view(hint)
    if get_origin(hint) is Literal:
        return type(get_args(hint)[0])
    if get_origin(hint) is Union:
        args = [a for a in get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return Optional[_omegaconf_type(args[0])]  # noqa: UP045
        return Any
    if get_origin(hint) is list:
        return list[_omegaconf_type(get_args(hint)[0])]
    return hint


@functools.cache
def _view(cls: type) -> type:
    """``cls`` as OmegaConf reads it: the same fields, names and defaults; types by :func:`_omegaconf_type`."""
    specs = []
    for f in fields(cls):
        t = _omegaconf_type(_hints(cls)[f.name])
        if is_dataclass(t):
            specs.append((f.name, t, dataclasses.field(default_factory=t)))
        elif f.default_factory is not dataclasses.MISSING:
            specs.append((f.name, t, dataclasses.field(default_factory=f.default_factory)))
        else:
            specs.append((f.name, t, dataclasses.field(default=f.default)))
    return dataclasses.make_dataclass(cls.__name__, specs)


def typed_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` merged onto the schema: every value converted to its key's type, or a ``ValueError``.

    The error names the key (``seeds[1]: Value 'abc' ...``, ``demos.nmu: Key 'nmu' not in 'DemosConfig'``).
    A key the config leaves out takes the schema's default. The result is in struct mode like Hydra's config,
    and its interpolations (``run_dir``) are kept. The switches' words and the ranges are checked by
    :func:`build`.
    """
    try:
        return OmegaConf.merge(OmegaConf.structured(_view(RecipeConfig)), cfg)
    except OmegaConfBaseException as e:
        raise ValueError(f"{e.full_key}: {str(e).splitlines()[0]}") from e


def build(cfg: DictConfig, cls: type = RecipeConfig) -> Any:
    """The dataclasses of a typed config (:func:`typed_config`): every group's ``__post_init__`` checks it."""
    return _build(cls, OmegaConf.to_container(cfg, resolve=True))


def _build(cls: type, data: dict) -> Any:
    kwargs = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        hint = _hints(cls)[f.name]
        kwargs[f.name] = _build(hint, data[f.name]) if is_dataclass(hint) else data[f.name]
    return cls(**kwargs)


def docs(cls: type = RecipeConfig, prefix: str = "") -> dict[str, str]:
    """``{dotted key: its doc}`` for every field of the schema (groups included, their fields after them)."""
    out = {}
    for f in fields(cls):
        out[prefix + f.name] = f.metadata.get("doc", "")
        hint = _hints(cls)[f.name]
        if is_dataclass(hint):
            out.update(docs(hint, f"{prefix}{f.name}."))
    return out


def defaults(cls: type = RecipeConfig, prefix: str = "") -> dict[str, Any]:
    """``{dotted key: its default}`` for every leaf field of the schema."""
    out = {}
    for f in fields(cls):
        hint = _hints(cls)[f.name]
        if is_dataclass(hint):
            out.update(defaults(hint, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    return out


def upgrade(flat: dict[str, Any]) -> dict[str, Any]:
    """A run's stored config (``{dotted key: value}``) in today's keys: renamed keys moved, removed keys dropped,
    keys added since then at their defaults; so that a resume compares like with like.

    >>> upgrade({"loss.tau_target": 0.01, "collector.num_envs": 1})["finetune.best_of_n.tau"]
    0.01
    """
    out = dict(flat)
    for key in REMOVED:
        out.pop(key, None)
    for old, new in RENAMED.items():
        value = out.get(old)
        if value is not None:
            out.update(dict.fromkeys(new, value))
        out[old] = None
    for key, value in defaults().items():
        out.setdefault(key, value)
    return out
