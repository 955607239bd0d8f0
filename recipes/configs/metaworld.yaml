# BC vs sigma-BC vs PostBC on one Meta-World v3 task: demos -> (ensemble) -> pretrain -> finetune -> evaluate.
# Run: .venv/bin/python -m recipes.metaworld_recipe [key=value ...]   (Hydra overrides, e.g. pretrain.method=[bc,postbc])
# The preset of the schema's defaults: every key's type, doc (the comment beside it) and checks are in
# postbc/pipeline/schema.py; tests/test_config_schema.py checks that values and comments match it.
run_dir: runs/metaworld/${env.task}_d${demos.num}_n${demos.noise_std} # outputs of this run (config, commit, seeds, results)
cache_dir: runs/metaworld/cache      # stage cache (demos, ensembles + annotations, pretrained checkpoints), shared by runs
resume: false                        # true: continue a killed run in run_dir (cached stages + finetuning checkpoints)
resume_force: false                  # true: resume even though the config differs from the run's config.yaml
seeds: [0, 1, 2]                     # one run per seed; each seed draws its own demo subset, shared by all methods
threads: 1                           # torch.set_num_threads per process (2 shared CPU cores: 1 thread, <= 2 processes)
progress: true                       # tqdm bars
device: auto                         # where pretraining, the ensemble fit and finetuning run: auto (cuda if available, else cpu) | cpu (the runs as before the key existed, bit for bit) | cuda | cuda:N | mps; envs stay on the CPU

env:
  task: push-v3                      # Meta-World v3 task name (metaworld/<task>), or any full env name (robosuite/lift)
  max_episode_steps: 150             # episode cut (Meta-World's own limit is 500; the push expert needs ~60-70 steps)
  reward: sparse                     # finetuning reward: sparse (success - 1 per step, as in PostBC/DSRL) or dense (MW v2 / 10)
  gamma: 0.9975                      # per-base-step discount: 0.9975**4 = 0.99 per 4-step chunk decision, DSRL's discount per decision (ajwagen/dsrl)

demos:
  num: 5                             # successful expert demonstrations (from the "demo" config pool)
  noise_std: 0.1                     # std of the Gaussian noise added to the scripted expert's actions
  only_success: true                 # keep successful episodes only
  source: null                       # a demo file or folder to learn from instead of the scripted expert (robomimic .hdf5, LeRobot or Minari folder, postbc demo folder); env.task is then the env that finetunes and evaluates, and each seed draws demos.num of its episodes
  format: auto                       # auto (from what the source is) | robomimic | lerobot | minari | postbc
  observation_keys: null             # the file's observation keys concatenated into "observation", in order (null: the reader's default)
  filter_key: null                   # robomimic: read only the demos of mask/<filter_key> (e.g. train, or MH's better / okay / worse)

policy:
  family: diffusion                  # diffusion (DDIM, epsilon prediction) or flow (rectified flow, Euler)
  horizon: 4                         # action chunk length H
  action_steps: 4                    # actions executed per chunk decision h (<= H)
  width: 256                         # residual-MLP width
  num_blocks: 3                      # residual blocks
  num_inference_steps: 8             # DDIM steps (diffusion) / Euler steps (flow)

posterior:
  num_members: 64                    # ensemble size K (paper: 100 on Robomimic; 64: the PostBC-calibrated study's choice)
  hidden_sizes: [128, 128]           # hidden widths of each member
  covariance: full                   # full or diag covariance over the flattened, normalized chunk
  bootstrap: trajectory              # trajectory | transition | noise resampling of the demos
  stopping: oob                      # steps: every member trains `steps` Adam steps; oob: each member keeps its parameters at its lowest out-of-bag loss, at most `steps` (default: the scale does not depend on the step cap)
  steps: 2000                        # Adam steps of the ensemble fit (the maximum with stopping=oob)
  batch_size: 256                    # minibatch per member
  lr: 0.001                          # Adam learning rate of the ensemble fit
  alpha: 1.0                         # PostBC noise scale (paper: 0.25-1 on Robomimic)
  beta: 0.5                          # share of samples whose target is noised (the paper's mixture: the clean target with probability 1 - beta); 1: every sample; 0.5: the calibrated study's choice

pretrain:
  method: [bc, sigma_bc, postbc]     # one of bc | sigma_bc | postbc, or a list (all on the same demos); scratch: none (finetune.method=sac)
  sigma: 0.1                         # sigma-BC isotropic noise std, normalized units (paper sweeps 0.025-0.1)
  steps: 3000                        # optimizer updates (train every method to convergence on its data)
  batch_size: 256                    # minibatch of chunks
  lr: 0.0003                         # AdamW peak learning rate of pretraining (warm-up + cosine)
  checkpoint_every: 500              # pretraining checkpoint period (resume inside the stage)
  obs_noise_std: 0.0                 # Gaussian noise on the conditioning observation of every pretraining sample, env units, one float or one per observation entry (Gaussian smoothing, Block et al. 2023: run the policy with the same std, postbc.transforms.smoothing_pair); 0: none

finetune:
  method: best_of_n                  # dsrl | dsrl_na | dppo | best_of_n | filtered_bc | none | sac (from scratch, pretrain.method=scratch; finetune.dsrl's settings)
  env_steps: 4000                    # finetuning budget in base-env steps (all methods)
  frames_per_batch: 250              # chunk decisions per collection round (best_of_n, dppo)
  best_of_n:
    num_samples: 16                  # N chunks sampled per decision, the critic's argmax executed (fixed before any run)
    expectile: 0.7                   # IQL expectile tau (PostBC: 0.5-0.9)
    width: 256                       # Q and V MLP width (2 hidden layers)
    utd_ratio: 1.0                   # critic gradient steps per collected chunk transition
    num_qvalue_nets: 2               # Q heads (IQL's clipped double Q); the actor ranks by their aggregate
    aggregate: min                   # min | mean | mean_std: pessimism of the ranking (an argmax picks what the critic overrates)
    demo_fraction: 0.25              # share of every critic batch drawn from the demos as chunk transitions (0: no demos)
    base_rounds: 1                   # collection rounds of the base policy (N = 1) before Best-of-N acts
    prefit_updates: 2000             # extra critic updates after the base rounds, before the first Best-of-N decision
    time_limit: bootstrap            # bootstrap: IQL's target bootstraps through the episode cut (the reported runs); terminal: the cut ends it and the critic reads the elapsed share of the episode (DSRL-SAC's semantics); docs/studies/best_of_n.md
    lr: 0.0003                       # Adam learning rate of the critics (Q and V)
    tau: 0.005                       # Polyak rate of the target critic
  dsrl:
    hidden: 256                      # critic / actor width (paper: 2048; scaled down for 2 CPU cores)
    num_layers: 3                    # hidden layers
    warmup_steps: 5000               # env steps with w ~ N(0, I) (the pretrained policy) before the actor acts; their utd_ratio x warmup_steps updates run when it ends (DSRL: ~24k on Robomimic)
    utd_ratio: 0.25                  # gradient steps per env step = 1 per 4-step decision (DSRL: 1.25 at width 2048; docs/studies/dsrl_metaworld.md)
    frames_per_batch: 1              # chunk decisions per collection: collect one, then update (DSRL: train_freq 1)
    reward_scale: 0.1                # DSRL-SAC's reward multiplier: chunk rewards -0.4, values in [-40, 0] instead of [-400, 0]
    alpha_init: 0.005                # SAC temperature at start, in scaled-reward units (make_dsrl_sac: the entropy bonus stays below one decision's reward)
    alpha_lr: 0.003                  # temperature learning rate, 10x the networks' (docs/studies/dsrl_metaworld.md)
    max_alpha: 0.03                  # temperature cap (scaled-reward units): bonus <= 0.03 x 6.5 nats ~ 0.2 per decision, half of one decision's reward; null: none
    tau: 0.01                        # Polyak rate of the target critics (docs/studies/dsrl_metaworld.md)
    target_entropy: null             # null: DSRL's 0 on the unit box = H*A*log(noise_bound) nats in TorchRL's units
    normalize_obs: true              # DSRL-SAC and DSRL-NA: actor and critics read the observation in the demos' [-1, 1] units (the policy's normalizer)
    noise_bound: 1.5                 # DSRL action magnitude (noise box)
    unit_box: true                   # DSRL-SAC: the actor acts on [-1, 1] and the noise is noise_bound x its action (DSRL's units: the entropy bonus carries no H*A*log(noise_bound) per decision); DSRL-NA always acts on the [-b, b] box
    na_demo_fraction: 0.0            # DSRL-NA: share of every batch drawn from the demos as executed chunks (Q^A learns from them); 0: none
    distill_cache: false             # DSRL-NA: each transition's distillation pair (a noise and its decoded chunk) drawn once when it enters the buffer, not per update (the policy is frozen): cheaper updates, another estimator of the same distillation loss
    mc_prefit_updates: 0             # DSRL-NA: regressions of Q^A on the warm-up's Monte Carlo returns when it ends, then a hard target copy; 0: none (docs/studies/dsrl_metaworld.md, Probe G)
    collector_backend: local         # DSRL-SAC / DSRL-NA collection: local (one TorchRL Collector here) or ray (TorchRL's RayCollector, num_collectors remote collectors of frames_per_batch decisions each, weights sent after every batch; postbc.distributed.make_collector)
    num_collectors: 1                # ray only: remote collectors, one CPU and one env each
    lr: 0.0003                       # Adam learning rate of the actor and the critics (DSRL-SAC, DSRL-NA, SAC from scratch)
    time_limit: terminal             # DSRL-SAC and SAC from scratch: the episode cut ends the TD target (DSRL's code treats timeouts as terminal) and the actor/critics read the elapsed share of the episode; bootstrap: cuts bootstrap (docs/studies/dsrl_metaworld.md)
  dppo:
    finetune_steps: 4                # K' last denoising steps finetuned
    num_epochs: 10                   # PPO epochs per batch (irom-lab/dppo: update_epochs 10)
    minibatch_size: 50               # PPO minibatch (chunk transitions): 10 x 5 = 50 gradient steps per 250-decision batch, 200 per 1k decisions
    critic_warmup_batches: 2         # the first batches train V only, so the first policy update sees a fitted critic (irom-lab/dppo: n_critic_warmup_itr 2)
    critic_width: 256                # V(s) width (2 hidden layers)
    actor_lr: 0.00001                # Adam learning rate of the finetuned denoising steps: irom-lab/dppo's robomimic actor_lr 1e-5 (docs/studies/dppo.md)
    critic_lr: 0.001                 # Adam learning rate of V(s): irom-lab/dppo's critic_lr 1e-3
    reward_scale: 0.1                # chunk-reward multiplier (irom-lab/dppo scales rewards by a running return std): returns in [-8, 0], not [-78, 0]
  filtered_bc:
    episodes_per_round: 20           # sampled episodes per round on the finetuning pool; the successful ones (up to their first success) join the demos
    updates_per_round: 500           # BC updates after a round with a new success (warm-up + cosine per round, EMA), on demos + kept episodes
    lr: 0.0001                       # AdamW peak learning rate of those updates (a third of pretraining's: the policy starts trained)
    exploration_std: 0.0             # Gaussian noise on every executed action of the rounds (env units, clipped to the box); kept episodes keep the executed actions

replay_buffer:
  size: 100000                       # finetuning replay capacity (chunk transitions)
  batch_size: 256                    # finetuning minibatch

eval:
  episodes: 20                       # held-out evaluation episodes per curve point
  split: eval                        # config pool of the evaluations: eval (reported runs) or finetune (tuning seeds); demo only with diagnostic_demo_split
  points: 4                          # evaluation points over the finetuning budget (plus the pretrained policy)
  other_actor_episodes: 0            # DSRL-SAC / DSRL-NA: episodes of the sampled actor beside the deterministic one at every point after the first (0: none)
  diagnostic_demo_split: false       # true: allow split=demo (evaluating on the demos' own configurations measures memorization; diagnostics only)

logger:
  backend: csv                       # csv (torchrl CSVLogger) | wandb (WandbLogger, offline) | none
  project: postbc                    # wandb project name

# Deprecated keys, kept so that older commands still run: null (unset), or a value that moves to the new
# key(s) with a DeprecationWarning (postbc.pipeline.schema.RENAMED)
optim:
  lr: null                           # deprecated: finetune.dsrl.lr and finetune.best_of_n.lr
loss:
  tau_target: null                   # deprecated: finetune.best_of_n.tau

hydra:
  run:
    dir: ${run_dir}/hydra            # Hydra's own output folder, inside the run directory
