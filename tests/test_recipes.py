"""Recipe smoke tests with tiny budgets: outputs, provenance, stage caching, validation, statistics.

The SIGKILL-and-resume check is in ``tests/test_recipe_kill_resume.py``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from postbc.metrics import curve_auc, iqm, pass_at, ratio_ci, steps_to_threshold, stratified_bootstrap_ci

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "seeds=[0]", "demos.num=2", "demos.noise_std=0.0", "env.max_episode_steps=80", "pretrain.steps=30",
    "pretrain.checkpoint_every=10",
    "posterior.steps=20", "posterior.num_members=4", "policy.width=32", "policy.num_blocks=1",
    "policy.num_inference_steps=2", "eval.episodes=1", "finetune.frames_per_batch=8", "finetune.best_of_n.width=16",
    "finetune.best_of_n.num_samples=2", "finetune.best_of_n.prefit_updates=8", "replay_buffer.batch_size=16",
    "progress=false",
]  # fmt: skip


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "configs"), version_base=None):
        return compose(config_name="metaworld", overrides=overrides)


def cached_stages(cache: Path) -> dict[str, int]:
    """Completed cache entries per stage."""
    return {s.name: sum((d / "DONE").exists() for d in s.iterdir()) for s in cache.iterdir()}


def test_statistics():
    assert iqm([0, 1, 2, 3, 4, 5, 6, 100]) == pytest.approx(3.5)  # the middle half: 2, 3, 4, 5
    point, lo, hi = stratified_bootstrap_ci({"a": [0.1, 0.2, 0.3], "b": [0.5, 0.6, 0.7]}, np.mean, reps=500)
    assert lo <= point <= hi and point == pytest.approx(0.4)
    r, rlo, rhi = ratio_ci({"a": [0.4, 0.4]}, {"a": [0.2, 0.2]}, reps=100)
    assert r == pytest.approx(2.0) and rlo == pytest.approx(2.0) and rhi == pytest.approx(2.0)
    curve = [{"env_steps": 0, "success_rate": 0.0}, {"env_steps": 100, "success_rate": 1.0}]
    assert curve_auc(curve, 200) == pytest.approx(0.75)  # 50 under the ramp + 100 held to the budget
    assert steps_to_threshold(curve, 0.5) == 100 and steps_to_threshold(curve, 1.1) == float("inf")
    assert pass_at(5, 0, 2) == 0.0 and pass_at(5, 5, 1) == 1.0 and pass_at(4, 1, 2) == pytest.approx(0.5)


@pytest.mark.learning
def test_recipe_runs_caches_stages_and_validates(tmp_path):
    from postbc import pipeline

    with pytest.raises(ValueError, match="pretrain.method"):
        pipeline.check_config(compose_cfg(["pretrain.method=[bc,gail]"]))
    with pytest.raises(ValueError, match="finetune.method"):
        pipeline.check_config(compose_cfg(["finetune.method=td3"]))
    with pytest.raises(ValueError, match="pretrain.method=scratch"):
        pipeline.check_config(compose_cfg(["finetune.method=sac", "pretrain.method=[bc,scratch]"]))
    with pytest.raises(ValueError, match="pretrain.method=scratch"):
        pipeline.check_config(compose_cfg(["finetune.method=best_of_n", "pretrain.method=scratch"]))
    with pytest.raises(ValueError, match="collector_backend: 'slurm'"):
        pipeline.check_config(compose_cfg(["finetune.dsrl.collector_backend=slurm"]))
    with pytest.raises(ValueError, match="num_collectors=2: >= 1, and 1 with collector_backend=local"):
        pipeline.check_config(compose_cfg(["finetune.dsrl.num_collectors=2"]))
    cache = tmp_path / "cache"
    base = [*TINY, f"cache_dir={cache}", "pretrain.method=[bc,postbc]", "finetune.method=none"]
    out = pipeline.run(compose_cfg([*base, f"run_dir={tmp_path / 'a'}"]))
    run_dir = tmp_path / "a"
    for name in ("config.yaml", "commit.txt", "seeds.json", "results.json", "curves.png"):
        assert (run_dir / name).exists(), name
    assert json.loads((run_dir / "seeds.json").read_text())["seeds"] == [0]
    assert {r["method"] for r in out["summary"]} == {"bc", "postbc"}
    stages = cached_stages(cache)
    assert stages == {"demos": 1, "ensemble": 1, "pretrain": 2}
    # a second run: bc's inputs are unchanged (demos, ensemble and bc weights reused: the same pretrained
    # success), postbc's alpha changed (re-pretrained on the cached ensemble annotations)
    out2 = pipeline.run(compose_cfg([*base, f"run_dir={tmp_path / 'b'}", "posterior.alpha=0.5"]))
    assert cached_stages(cache) == {"demos": 1, "ensemble": 1, "pretrain": 3}
    assert out2["runs"]["bc"]["0"]["pretrained_success"] == out["runs"]["bc"]["0"]["pretrained_success"]
    # Gaussian smoothing: observation noise on the pretraining samples is a pretraining input (bc and postbc
    # re-pretrained, on the cached demos and ensemble), the PostBC targets still noised
    pipeline.run(compose_cfg([*base, f"run_dir={tmp_path / 'c'}", "pretrain.obs_noise_std=0.05"]))
    assert cached_stages(cache) == {"demos": 1, "ensemble": 1, "pretrain": 5}
    # the noise reaches the samples: had it not (its own generator, not the global RNG), the smoothed
    # policies would equal bc's / postbc's weight for weight
    weights = [torch.load(p, weights_only=True)["policy"] for p in sorted((cache / "pretrain").glob("*/policy.pt"))]
    assert len(weights) == 5
    for i in range(5):
        for j in range(i):
            assert any(not torch.equal(weights[i][k], weights[j][k]) for k in weights[i]), (i, j)
    with pytest.raises(FileExistsError):
        pipeline.run(compose_cfg([*base, f"run_dir={run_dir}"]))
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    with pytest.raises(ValueError, match=r"pretrain.steps: 30 -> 40\n.*resume_force=true"):
        pipeline.run(compose_cfg([*base, f"run_dir={run_dir}", "resume=true", "pretrain.steps=40"]))
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before  # refused: untouched


def test_sac_from_scratch_needs_no_demos(tmp_path):
    from postbc import pipeline

    cache = tmp_path / "cache"
    cfg = compose_cfg([*TINY, f"cache_dir={cache}", f"run_dir={tmp_path / 'sac'}", "pretrain.method=scratch",
                       "finetune.method=sac", "finetune.env_steps=48", "finetune.dsrl.warmup_steps=16",
                       "finetune.dsrl.hidden=16", "finetune.dsrl.num_layers=1", "finetune.dsrl.utd_ratio=0.5",
                       "eval.points=2"])  # fmt: skip
    row = pipeline.run(cfg)["runs"]["scratch"]["0"]
    assert row["num_demos"] == 0 and not cache.exists()  # no demo, ensemble or pretraining stage ran
    assert [p["env_steps"] for p in row["curve"]][0] == 0 and row["curve"][-1]["env_steps"] >= 48
    assert len(row["curve"]) >= 3 and row["auc"] is not None


@pytest.mark.learning
def test_recipe_dppo_runs_with_critic_warmup(tmp_path):
    """The recipe's DPPO stage end to end on a tiny config: points at 0 and at each crossing of the schedule."""
    from postbc import pipeline

    cfg = compose_cfg([*TINY, f"cache_dir={tmp_path / 'cache'}", f"run_dir={tmp_path / 'run'}", "pretrain.method=bc",
                       "finetune.method=dppo", "finetune.env_steps=200", "finetune.dppo.minibatch_size=8",
                       "finetune.dppo.finetune_steps=2"])  # fmt: skip
    out = pipeline.run(cfg)
    curve = json.loads((tmp_path / "run" / "results.json").read_text())["runs"]["bc"]["0"]["curve"]
    steps = [p["env_steps"] for p in curve]
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] >= 150, steps
    assert {r["method"] for r in out["summary"]} == {"bc"}


def _build_stage_in_a_process(args):
    root, counter = args
    from postbc.pipeline import StageCache

    def build():
        with open(counter, "a") as f:
            f.write("built\n")
        time.sleep(0.5)  # long enough for the other process to ask meanwhile
        return 42

    obj, _ = StageCache(root).get("stage", {"x": 1}, build, lambda o, d: (d / "obj.txt").write_text(str(o)),
                                  lambda d: int((d / "obj.txt").read_text()))  # fmt: skip
    return obj


def test_two_processes_never_build_the_same_stage_twice(tmp_path):
    import multiprocessing

    counter = tmp_path / "builds.txt"
    with multiprocessing.get_context("fork").Pool(2) as pool:
        objs = pool.map(_build_stage_in_a_process, [(tmp_path / "cache", counter)] * 2)
    assert objs == [42, 42] and counter.read_text() == "built\n"


def test_a_killed_builders_claim_does_not_block_the_next_build(tmp_path):
    import signal
    import subprocess
    import sys

    from postbc.pipeline import StageCache

    cache = StageCache(tmp_path / "cache")
    code = ("import time; from postbc.pipeline import StageCache; "
            f"StageCache({str(tmp_path / 'cache')!r}).get('stage', {{'x': 1}}, lambda: time.sleep(60), "
            "lambda o, d: None, lambda d: None)")  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT)
    claim = cache.dir("stage", {"x": 1}) / "CLAIM"
    deadline = time.time() + 60
    while not (claim.exists() and claim.read_text()) and time.time() < deadline:
        time.sleep(0.05)
    assert json.loads(claim.read_text())["pid"] == proc.pid  # the builder holds the claim
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.time()
    obj, hit = cache.get("stage", {"x": 1}, lambda: 7, lambda o, d: (d / "o").write_text(str(o)),
                         lambda d: int((d / "o").read_text()))  # fmt: skip
    assert (obj, hit) == (7, False) and time.time() - t0 < 5


@pytest.mark.learning
def test_recipe_dsrl_na_learns_from_demo_chunks(tmp_path, monkeypatch):
    """DSRL-NA with ``na_demo_fraction``: the demos reach the loop in the noise env's keys, and it runs."""
    import importlib

    from postbc import pipeline

    loop = importlib.import_module("postbc.train.finetune_dsrl")  # the module (the package exports the function)
    passed = {}
    real = loop.finetune_dsrl

    def spy(*args, **kwargs):
        passed.update(demos=kwargs["demos"], fraction=kwargs["demo_fraction"])
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "finetune_dsrl", spy)
    cfg = compose_cfg([*TINY, f"cache_dir={tmp_path / 'cache'}", f"run_dir={tmp_path / 'run'}", "pretrain.method=bc",
                       "finetune.method=dsrl_na", "finetune.env_steps=48", "finetune.dsrl.warmup_steps=16",
                       "finetune.dsrl.hidden=16", "finetune.dsrl.num_layers=1", "finetune.dsrl.utd_ratio=0.25",
                       "finetune.dsrl.na_demo_fraction=0.25", "eval.points=2"])  # fmt: skip
    row = pipeline.run(cfg)["runs"]["bc"]["0"]
    demos = passed["demos"]
    assert passed["fraction"] == 0.25 and demos.shape[0] > 0
    chunk = demos["next", "executed_chunk"]
    assert chunk.shape[-1] == cfg.policy.action_steps * 4 and (demos["action"] == 0).all()  # noise: a placeholder
    assert torch.all(demos["next", "reward"] <= 0) and torch.all(demos["next", "reward"] >= -0.4 - 1e-6)  # scaled
    assert row["curve"][-1]["env_steps"] >= 48


@pytest.mark.learning
def test_recipe_best_of_n_with_terminal_time_limit_cuts(tmp_path, monkeypatch):
    """``finetune.best_of_n.time_limit=terminal``: a cut ends IQL's target and the critic reads the time, demos too."""
    from postbc import pipeline
    from postbc.pipeline import finetuning  # the module whose stage calls the loop

    passed = {}
    real = finetuning.finetune_best_of_n

    def spy(env, actor, loss, schedule, **kwargs):
        passed.update(loss=loss, actor=actor, demos=kwargs["replay_buffer"].offline_buffer[:])
        return real(env, actor, loss, schedule, **kwargs)

    monkeypatch.setattr(finetuning, "finetune_best_of_n", spy)
    cfg = compose_cfg([*TINY, f"cache_dir={tmp_path / 'cache'}", f"run_dir={tmp_path / 'run'}", "pretrain.method=bc",
                       "finetune.method=best_of_n", "finetune.env_steps=64", "finetune.best_of_n.time_limit=terminal",
                       "eval.points=2"])  # fmt: skip
    row = pipeline.run(cfg)["runs"]["bc"]["0"]
    assert passed["loss"].tensor_keys.terminated == "done"
    assert passed["loss"].value_estimator.tensor_keys.terminated == "done"  # what the TD target reads
    assert passed["actor"].critic_observation_key == pipeline.TIMED_OBSERVATION
    demos = passed["demos"]
    now, nxt = demos[pipeline.TIMED_OBSERVATION][:, -1:], demos["next", pipeline.TIMED_OBSERVATION][:, -1:]  # (N, 1)
    elapsed = demos["next", "executed_steps"].float() / cfg.env.max_episode_steps  # (N, 1)
    assert demos[pipeline.TIMED_OBSERVATION].shape[-1] == 40  # Meta-World's 39 + the time
    torch.testing.assert_close(nxt - now, elapsed)
    assert bool((now >= 0).all()) and bool((nxt <= 1).all())
    assert row["curve"][-1]["env_steps"] >= 64
    with pytest.raises(ValueError, match="finetune.best_of_n.time_limit"):
        pipeline.check_config(compose_cfg(["finetune.best_of_n.time_limit=never"]))


def test_the_schema_types_every_key_of_the_yaml_and_changes_no_default():
    """``typed_config`` keeps every default value and its Python type; a wrong type or an unknown key fails."""
    from omegaconf import OmegaConf

    from postbc.pipeline import typed_config

    cfg = compose_cfg([])
    plain = OmegaConf.to_container(cfg, resolve=True)
    typed = OmegaConf.to_container(typed_config(cfg), resolve=True)

    def leaves(d, prefix=""):
        for k, v in d.items():
            yield from leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [(prefix + k, v)]

    assert {k: (v, type(v)) for k, v in leaves(plain)} == {k: (v, type(v)) for k, v in leaves(typed)}
    with pytest.raises(ValueError, match=r"policy.width: Value 'wide' of type 'str' could not be converted"):
        typed_config(compose_cfg(["policy.width=wide"]))
    with pytest.raises(ValueError, match=r"finetune.dsrl.hiden: Key 'hiden' not in 'DSRLConfig'"):
        typed_config(compose_cfg(["+finetune.dsrl.hiden=64"]))


def test_the_sparse_reward_is_success_minus_one_on_meta_world_and_its_specs_hold():
    """The recipe's base env pays ``success - 1`` per step; its chunk env's reward spec covers the chunk sums."""
    from torchrl.envs import check_env_specs

    from postbc import pipeline
    from postbc.envs import make_expert

    cfg = pipeline.check_config(compose_cfg([]))
    env = pipeline.make_base_env(cfg, "eval", 0)
    check_env_specs(env)
    rollout = env.rollout(150, make_expert("metaworld/push-v3", noise_std=0.0, seed=0), break_when_any_done=True)
    success = rollout["next", "success"]
    assert bool(success[-1]) and not bool(success[:-1].any())  # the noiseless expert ends the episode in success
    assert torch.equal(rollout["next", "reward"], success.to(torch.float32) - 1)  # -1 per step, 0 at success
    check_env_specs(pipeline.make_chunk_env(cfg, "eval", 0))


def test_the_recipes_old_names_resolve_to_the_pipeline_with_a_deprecation_warning():
    """``recipes.metaworld_recipe.<stage>`` (the names the recipe held before its stages moved) still works."""
    from postbc import pipeline
    from postbc.pipeline import schema
    from recipes import metaworld_recipe as recipe

    for name in ("demo_stage", "pretrain_stage", "make_base_env", "check_config", "TIMED_OBSERVATION"):
        with pytest.warns(DeprecationWarning, match=f"recipes.metaworld_recipe.{name} moved: import it from postbc"):
            assert getattr(recipe, name) is getattr(pipeline, name)
    with pytest.warns(DeprecationWarning):
        assert recipe.MW_EPISODE_LIMIT == pipeline.EPISODE_LIMIT == 500
    with pytest.warns(DeprecationWarning):
        assert recipe.MetaWorldConfig is schema.MetaWorldConfig is pipeline.RecipeConfig
    with pytest.raises(AttributeError, match="no attribute 'no_such_stage'"):
        recipe.no_such_stage  # noqa: B018
    from recipes import metaworld_schema

    with pytest.warns(DeprecationWarning, match="recipes.metaworld_schema.typed_config moved"):
        assert metaworld_schema.typed_config is pipeline.typed_config
    with pytest.warns(DeprecationWarning):
        assert metaworld_schema.MetaWorldConfig is pipeline.RecipeConfig
