"""The coverage toy: BC, sigma-BC and PostBC pretrained on the same few demos, then Best-of-N.

A contextual bandit (``postbc.envs.bandit.ContextualBandit``): the context is an angle theta, the rewarding
actions a small disc around ``target(theta)``. The demonstrator is precise on the *dense* half of the circle
(64 demos, action noise 0.02) and imprecise on the *sparse* half (12 demos, noise 0.2), so its own demos
rarely land in the disc there. Three diffusion policies are pretrained on the same demos with the same
network, steps, seed and normalizer, and differ only in their targets:

* **BC** on the demo actions,
* **sigma-BC** on the demo actions plus isotropic noise, std ``sigma = 0.1`` in normalized units,
* **PostBC** on the demo actions plus ``alpha * L(s) w`` (``alpha = 1``, ``w ~ N(0, I)``), ``L L^T`` the
  covariance of a bootstrap ensemble's predictions at the demo state.

On held-out contexts of each half it measures coverage as ``pass@k`` with the true reward (the probability
that at least one of k sampled actions lands in the disc: what Best-of-k with an ideal critic reaches), then
runs Best-of-16 with a *learned* IQL critic fit on rollouts. One seed at small budgets, so the numbers are
noisy; the 20-seed study is ``python -m recipes.coverage_toy`` (its library code: ``postbc.toys.coverage``).
"""

import math

import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.modules import MLP, ValueOperator

from postbc.data import Normalizer, demo_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.losses import DiffusionLoss
from postbc.losses.best_of_n import make_best_of_n
from postbc.modules import DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import FinetuneSchedule, finetune_best_of_n, pretrain
from postbc.transforms import ExecuteChunk, IsotropicNoise, PosteriorNoise

torch.manual_seed(0)
torch.set_num_threads(1)  # tiny networks: more threads only add overhead
RADIUS, BEST_OF, SEED = 0.12, 16, 0
HALVES = {"dense": 0.0, "sparse": math.pi}  # each half of the circle: theta in [offset, offset + pi)
env = ContextualBandit(radius=RADIUS)


def observe(theta):  # the bandit's observation of a context angle: (cos theta, sin theta), [N, 2]
    return torch.stack([theta.cos(), theta.sin()], -1)


def half_contexts(n, half, generator):  # n angles uniform on one half of the circle
    return HALVES[half] + math.pi * torch.rand(n, generator=generator)


# 1. The demos, one step each: precise where they are dense, imprecise where they are sparse.
gen = torch.Generator().manual_seed(SEED)
parts = []
for half, n, noise in (("dense", 64, 0.02), ("sparse", 12, 0.2)):
    obs = observe(half_contexts(n, half, gen))
    action = (env.target(obs) + noise * torch.randn(n, 2, generator=gen)).clamp(-1, 1)
    parts.append(TensorDict(observation=obs, action=action, batch_size=[n]))
demos = torch.cat(parts)
demos["episode"] = torch.arange(demos.shape[0])  # one-step episodes: the ensemble resamples them
in_disc = env.is_success(demos["observation"], demos["action"]).squeeze(-1)
print(f"demos in the disc: dense {int(in_disc[:64].sum())} of 64, sparse {int(in_disc[64:].sum())} of 12")

# 2. The posterior: 32 regressors on bootstrap resamples of the demos. Where the demos are dense they agree,
#    where they are sparse they disagree, and their covariance is the noise PostBC adds to the targets.
norm = Normalizer.fit(demos, action_low=-torch.ones(2), action_high=torch.ones(2))  # the box -> [-1, 1]
ensemble = PosteriorEnsemble(2, 2, num_members=32, hidden_sizes=(64, 64), normalizer=norm)
ensemble.fit(demos, steps=600, batch_size=32, lr=3e-3, seed=SEED, progress=False, stopping="steps")
annotated = ensemble.annotate(demos)  # adds the per-row noise factor the PostBC transform reads
held_out = torch.Generator().manual_seed(10_000 + SEED)  # evaluation contexts, never a demo context
eval_obs = {half: observe(half_contexts(64, half, held_out)) for half in HALVES}
post_std = {h: ensemble.posterior(o)["cov"].diagonal(dim1=-2, dim2=-1).sqrt().mean().item()
            for h, o in eval_obs.items()}  # fmt: skip
print(f"posterior std (env units): dense {post_std['dense']:.3f}, sparse {post_std['sparse']:.3f}")

# 3. Three policies, one difference: the replay-buffer transform that writes "action_target".
policies = {}
for method, transform in (("bc", None),
                          ("sigma_bc", IsotropicNoise(0.1, normalizer=norm, seed=SEED)),
                          ("postbc", PosteriorNoise(1.0, normalizer=norm, seed=SEED))):  # fmt: skip
    torch.manual_seed(SEED)  # the same initial weights for every method
    policy = DiffusionPolicy(2, 2, horizon=1, normalizer=norm, width=64, num_blocks=2)
    loss = DiffusionLoss(policy)
    if transform is not None:
        loss.set_keys(action="action_target")  # train on the noised targets instead of the demo actions
    pretrain(loss, demo_buffer(annotated, batch_size=128, transform=transform, seed=SEED), steps=1500, lr=2e-3,
             progress=False)  # fmt: skip
    policies[method] = policy.eval()

# 4. Coverage with the true reward: sample 64 actions per held-out context; pass@k is the chance that at
#    least one of k of them lands in the disc, averaged over contexts (pass@1 is the pretrained success).
coverage = {}
for method, policy in policies.items():
    for half, obs in eval_obs.items():
        with torch.no_grad():
            samples = policy.sample(TensorDict(observation=obs, batch_size=[obs.shape[0]]), 64)[..., 0, :]
        p = env.is_success(obs.expand(64, -1, -1), samples).squeeze(-1).float().mean(0)  # per-context hit rate
        coverage[method, half] = {f"pass@{k}": (1 - (1 - p) ** k).mean().item() for k in (1, 4, BEST_OF)}
        coverage[method, half]["std"] = samples.std(0).mean().item()  # spread of the sampled actions


# 5. Best-of-16 with a learned critic, for BC and PostBC: the policy stays frozen; an IQL Q ranks 16 samples
#    and the best is executed. Two rounds of 256 env steps on "finetune" contexts of both halves (the first
#    collected with the pretrained policy, then with Best-of-N), each followed by 2 critic updates per env step.
#    The driver evaluates on 100 held-out sparse "eval" contexts (disjoint config ids) at 0 env steps (the
#    pretrained policy, sampled) and after each round; the dense half is evaluated once at the end.
def half_config_ids(half, start, n):  # the first n config ids from `start` whose context lies on `half`
    ids, i = [], start
    while len(ids) < n:
        if (ContextualBandit.context_of(i) < math.pi) == (half == "dense"):
            ids.append(i)
        i += 1
    return ids


def finetune(policy):
    torch.manual_seed(SEED)
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[128, 128]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[128, 128]), in_keys=["observation"])
    actor, iql = make_best_of_n(policy, q, v, BEST_OF, num_qvalue_nets=1, expectile=0.7)
    configs = half_config_ids("dense", 1_000_000, 500) + half_config_ids("sparse", 1_000_000, 500)
    train_env = SerialEnv(16, [lambda i=i: TransformedEnv(ContextualBandit(radius=RADIUS, configs=configs[i::16],
                                                                          seed=SEED + i), ExecuteChunk(1, gamma=0.9))
                               for i in range(16)])  # 16 bandits: the actor ranks 16 contexts per call  # fmt: skip
    eval_envs = {h: ContextualBandit(radius=RADIUS, configs=half_config_ids(h, 2_000_000, 100), seed=SEED)
                 for h in HALVES}  # fmt: skip
    schedule = FinetuneSchedule(total_steps=512, eval_every=256, eval_episodes=100, eval_seed=SEED, progress=False)
    out = finetune_best_of_n(train_env, actor, iql, schedule, frames_per_batch=256, buffer_size=512, batch_size=256,
                             utd_ratio=2.0, lr=1e-3, gamma=0.9, eval_env=eval_envs["sparse"])  # fmt: skip
    dense = evaluate(actor.chunk_policy(), eval_envs["dense"], 100, seed=SEED, progress=False)["success_rate"]
    return {"dense": dense, "sparse": out["curve"][-1]["success_rate"], "curve": out["curve"]}


finetuned = {method: finetune(policies[method]) for method in ("bc", "postbc")}  # sigma-BC: see the page

# 6. The table: pass@k and the spread of the samples per half (true reward, 64 held-out contexts), then the
#    learned critic's Best-of-16 (100 held-out episodes per half; the sparse curve from 0 to 512 env steps).
#    Where the demos are dense PostBC should keep BC's precision (pass@1) and sigma-BC, which widens
#    everywhere, loses some; where they are sparse PostBC's wider samples should cover the disc more often
#    (pass@16) than BC's. Whether a *learned* critic turns that coverage into success is a separate question.
print(f"\n{'method':<9} {'half':<7} {'pass@1':>7} {'pass@4':>7} {'pass@16':>8} {'std':>6} {'BoN-16, learned Q':>18}"
      f"   at 0 / 256 / 512 env steps")
for method in policies:
    for half in HALVES:
        c, bon = coverage[method, half], finetuned.get(method)
        curve = " -> ".join(f"{p['success_rate']:.2f}" for p in bon["curve"]) if bon and half == "sparse" else ""
        print(f"{method:<9} {half:<7} {c['pass@1']:>7.3f} {c['pass@4']:>7.3f} {c['pass@16']:>8.3f} {c['std']:>6.3f} "
              f"{f'{bon[half]:.2f}' if bon else '-':>18}   {curve}".rstrip())

assert post_std["sparse"] > 2 * post_std["dense"], post_std  # the ensemble is unsure only where demos are few
for method in ("bc", "postbc"):
    assert coverage[method, "dense"]["pass@1"] > 0.9, coverage  # precise where the demonstrator was
assert coverage["postbc", "sparse"]["std"] > coverage["bc", "sparse"]["std"], coverage  # wider where sparse
assert all(0 <= finetuned[m][h] <= 1 for m in finetuned for h in HALVES), finetuned
gain = {k: coverage["postbc", "sparse"][k] - coverage["bc", "sparse"][k] for k in ("pass@1", f"pass@{BEST_OF}")}
print(f"\nPostBC - BC, sparse half: pass@1 {gain['pass@1']:+.3f}, pass@{BEST_OF} {gain[f'pass@{BEST_OF}']:+.3f}, "
      f"learned-Q Best-of-{BEST_OF} {finetuned['postbc']['sparse'] - finetuned['bc']['sparse']:+.2f} (one seed)")
