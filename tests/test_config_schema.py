"""The recipe's config: one schema (postbc.pipeline.schema) with a default and a doc per key; YAMLs are presets.

``recipes/configs/metaworld.yaml`` lists every key with the schema's default as its value and the schema's
doc as its comment (checked here), so that the file a user reads and the schema cannot drift; the other presets
list only what they change.
"""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from postbc.pipeline import check_config, schema

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "recipes" / "configs"
YAML = CONFIGS / "metaworld.yaml"


def flat(node, prefix=""):
    """``{dotted key: value}`` of a config's leaves (a dict-valued entry is a group, anything else a leaf)."""
    out = {}
    for key, value in node.items():
        out.update(flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def preset(path: Path) -> dict:
    tree = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    tree.pop("hydra", None)  # Hydra's own settings (the run directory), not the recipe's
    tree.pop("defaults", None)  # a preset's base config
    return flat(tree)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_yaml_key_of_every_preset_is_in_the_schema(path: Path):
    assert set(preset(path)) - set(schema.defaults()) == set(), "YAML keys the schema does not know"


def test_every_schema_field_has_a_doc():
    docs = schema.docs()
    assert len(docs) > 100
    assert [k for k, text in docs.items() if not text.strip()] == []
    assert [k for k, text in docs.items() if "\n" in text] == [], "a doc is one line"


def test_the_schema_defaults_are_the_yaml_values_and_its_docs_the_yaml_comments():
    """metaworld.yaml lists every key: its value is the schema's default, its comment the schema's doc."""
    assert preset(YAML) == schema.defaults()
    docs, stack, checked = schema.docs(), [], 0
    for number, line in enumerate(YAML.read_text().splitlines(), 1):
        m = re.match(r"^(\s*)([A-Za-z_]\w*):\s*(.*)$", line)
        if m is None:
            continue
        stack = [*stack[: len(m.group(1)) // 2], m.group(2)]
        value, _, comment = m.group(3).partition(" # ")
        if stack[0] == "hydra" or not value.strip():
            continue  # Hydra's setting, or a group header (its value is the block below)
        checked += 1
        key = ".".join(stack)
        assert comment.strip() == docs[key], f"line {number}: {key}'s comment is not its doc in the schema"
    assert checked == len(schema.defaults())


def test_the_schema_alone_is_a_valid_config():
    """A user's own YAML may leave keys out: they take the schema's defaults (LeRobot's style)."""
    cfg = check_config(OmegaConf.create({"env": {"task": "reach-v3"}, "demos": {"num": 3}}))
    assert cfg.demos.num == 3 and cfg.policy.horizon == 4 and cfg.finetune.best_of_n.tau == 0.005


# every range check of a group's __post_init__ (and of the top level's), with a value it refuses
REFUSED = [
    ("seeds", "[]"), ("seeds", "[-1]"), ("threads", "0"), ("device", "tpu"),
    ("env.max_episode_steps", "0"), ("env.gamma", "0"), ("env.gamma", "1.5"), ("env.reward", "shaped"),
    ("demos.num", "0"), ("demos.noise_std", "-1"), ("demos.noise_std", "inf"), ("demos.format", "csv"),
    ("policy.family", "gan"), ("policy.horizon", "0"), ("policy.action_steps", "0"), ("policy.width", "0"),
    ("policy.num_blocks", "0"), ("policy.num_inference_steps", "0"),
    ("posterior.num_members", "0"), ("posterior.hidden_sizes", "[128,0]"), ("posterior.covariance", "low"),
    ("posterior.bootstrap", "none"), ("posterior.stopping", "never"), ("posterior.steps", "0"),
    ("posterior.batch_size", "0"), ("posterior.lr", "0"), ("posterior.alpha", "nan"), ("posterior.beta", "1.5"),
    ("pretrain.method", "[]"), ("pretrain.method", "gail"), ("pretrain.sigma", "-0.1"), ("pretrain.steps", "0"),
    ("pretrain.batch_size", "0"), ("pretrain.lr", "-1"), ("pretrain.checkpoint_every", "0"),
    ("pretrain.obs_noise_std", "[0.1,-1]"),
    ("finetune.method", "td3"), ("finetune.env_steps", "-1"), ("finetune.frames_per_batch", "0"),
    ("finetune.best_of_n.num_samples", "0"), ("finetune.best_of_n.expectile", "1.0"),
    ("finetune.best_of_n.width", "0"), ("finetune.best_of_n.utd_ratio", "0"),
    ("finetune.best_of_n.num_qvalue_nets", "0"), ("finetune.best_of_n.aggregate", "max"),
    ("finetune.best_of_n.demo_fraction", "1.0"), ("finetune.best_of_n.base_rounds", "-1"),
    ("finetune.best_of_n.prefit_updates", "-1"), ("finetune.best_of_n.time_limit", "never"),
    ("finetune.best_of_n.lr", "0"), ("finetune.best_of_n.tau", "0"),
    ("finetune.dsrl.hidden", "0"), ("finetune.dsrl.num_layers", "0"), ("finetune.dsrl.warmup_steps", "-1"),
    ("finetune.dsrl.utd_ratio", "0"), ("finetune.dsrl.frames_per_batch", "0"), ("finetune.dsrl.reward_scale", "0"),
    ("finetune.dsrl.alpha_init", "0"), ("finetune.dsrl.alpha_lr", "0"), ("finetune.dsrl.max_alpha", "0"),
    ("finetune.dsrl.tau", "1.5"), ("finetune.dsrl.target_entropy", "nan"), ("finetune.dsrl.noise_bound", "0"),
    ("finetune.dsrl.na_demo_fraction", "1.0"), ("finetune.dsrl.mc_prefit_updates", "-1"),
    ("finetune.dsrl.time_limit", "never"), ("finetune.dsrl.collector_backend", "slurm"),
    ("finetune.dsrl.num_collectors", "0"), ("finetune.dsrl.lr", "inf"),
    ("finetune.dppo.finetune_steps", "0"), ("finetune.dppo.num_epochs", "0"), ("finetune.dppo.minibatch_size", "0"),
    ("finetune.dppo.critic_warmup_batches", "-1"), ("finetune.dppo.critic_width", "0"),
    ("finetune.dppo.actor_lr", "0"), ("finetune.dppo.critic_lr", "0"), ("finetune.dppo.reward_scale", "0"),
    ("finetune.filtered_bc.episodes_per_round", "0"), ("finetune.filtered_bc.updates_per_round", "0"),
    ("finetune.filtered_bc.lr", "0"), ("finetune.filtered_bc.exploration_std", "-1"),
    ("replay_buffer.size", "0"), ("replay_buffer.batch_size", "0"),
    ("eval.episodes", "0"), ("eval.split", "train"), ("eval.split", "demo"), ("eval.points", "0"),
    ("eval.other_actor_episodes", "-1"), ("logger.backend", "tensorboard"),
]  # fmt: skip


def test_every_numeric_and_switch_key_has_a_refused_value_here():
    """Every key whose type is a number or a switch appears in REFUSED (so a new key comes with its check)."""
    free = {"run_dir", "cache_dir", "resume", "resume_force", "progress", "env.task", "demos.only_success",
            "demos.source", "demos.observation_keys", "demos.filter_key", "finetune.dsrl.normalize_obs",
            "finetune.dsrl.unit_box", "finetune.dsrl.distill_cache", "eval.diagnostic_demo_split", "logger.project",
            *schema.RENAMED}  # fmt: skip
    assert set(schema.defaults()) - free - {k for k, _ in REFUSED} == set()


@pytest.mark.parametrize(("key", "value"), REFUSED, ids=[f"{k}={v}" for k, v in REFUSED])
def test_each_check_refuses_naming_its_key(key: str, value: str):
    from tests.test_recipes import compose_cfg

    with pytest.raises(ValueError, match=rf"^{re.escape(key)}\b"):
        check_config(compose_cfg([f"{key}={value}"]))


def test_the_cross_group_checks_name_both_keys():
    from tests.test_recipes import compose_cfg

    for overrides, names in [
        (["finetune.method=sac"], r"finetune.method=sac .* pretrain.method=scratch"),
        (["finetune.method=dppo", "policy.family=flow"], r"finetune.method=dppo needs policy.family=diffusion"),
        (["policy.action_steps=8"], r"policy.action_steps \(8\) must be <= policy.horizon"),
        (["env.max_episode_steps=500"], r"finetune.dsrl.time_limit=terminal needs .*env.max_episode_steps < 500"),
    ]:
        with pytest.raises(ValueError, match=names):
            check_config(compose_cfg(overrides))
    assert check_config(compose_cfg(["eval.split=demo", "eval.diagnostic_demo_split=true"])).eval.split == "demo"


@pytest.mark.parametrize(("old", "value"), [("optim.lr", 0.001), ("loss.tau_target", 0.02)])
def test_a_deprecated_key_warns_and_sets_its_new_keys(old: str, value: float):
    from tests.test_recipes import compose_cfg

    given = compose_cfg([f"{old}={value}"])
    with pytest.warns(DeprecationWarning, match=rf"config key {re.escape(old)} is deprecated: use "
                                                 rf"{re.escape(' and '.join(schema.RENAMED[old]))}"):  # fmt: skip
        cfg = check_config(given)
    assert [OmegaConf.select(cfg, k) for k in schema.RENAMED[old]] == [value] * len(schema.RENAMED[old])
    assert OmegaConf.select(cfg, old) is None and OmegaConf.select(given, old) == value  # the caller's config stays
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        check_config(compose_cfg([]))  # unset: no warning


def test_a_deprecated_keys_bad_value_names_both_keys():
    from tests.test_recipes import compose_cfg

    with pytest.warns(DeprecationWarning), pytest.raises(
        ValueError, match=r"finetune.best_of_n.tau: need a value in \(0.0, 1.0\], got 2.0 \(set by the deprecated "
                          r"key loss.tau_target\)"):  # fmt: skip
        check_config(compose_cfg(["loss.tau_target=2"]))


def test_a_resume_of_a_run_stored_with_the_old_keys_sees_no_difference():
    from postbc.pipeline.run_dir import config_diff

    new = OmegaConf.to_yaml(check_config(OmegaConf.create({})), resolve=True)
    old = OmegaConf.create(OmegaConf.to_container(OmegaConf.create(new)))
    old.finetune.best_of_n.pop("tau"), old.finetune.best_of_n.pop("lr"), old.finetune.dsrl.pop("lr"), old.pop("device")
    old.optim.lr, old.loss.tau_target, old.collector = 0.0003, 0.005, {"num_envs": 1}
    assert config_diff(OmegaConf.to_yaml(old), new, upgrade=schema.upgrade) == []
    old.loss.tau_target = 0.01
    assert config_diff(OmegaConf.to_yaml(old), new, upgrade=schema.upgrade) == ["finetune.best_of_n.tau: 0.01 -> 0.005"]


def test_device_auto_is_the_cpu_here_and_keeps_the_stage_cache_keys(monkeypatch):
    """``device=auto`` resolves to cuda where available, else cpu; on the CPU the library gets ``device=None``."""
    import torch

    from postbc.pipeline import ensemble_inputs, pretrain_inputs
    from postbc.pipeline.config_checks import run_device
    from tests.test_recipes import compose_cfg

    auto, cpu = check_config(compose_cfg([])), check_config(compose_cfg(["device=cpu"]))
    assert run_device(cpu) is None
    assert run_device(auto) == (torch.device("cuda") if torch.cuda.is_available() else None)
    if not torch.cuda.is_available():
        assert pretrain_inputs(auto, "postbc", 0) == pretrain_inputs(cpu, "postbc", 0)
        assert "device" not in pretrain_inputs(auto, "postbc", 0) and "device" not in ensemble_inputs(auto, 0)
    import postbc.pipeline.ensemble as ensemble_module
    import postbc.pipeline.pretraining as pretraining_module

    for module in (pretraining_module, ensemble_module):  # another device: its own cache entries
        monkeypatch.setattr(module, "run_device", lambda cfg: torch.device("cuda"))
    assert pretrain_inputs(cpu, "postbc", 0)["device"] == ensemble_inputs(cpu, 0)["device"] == "cuda"


@pytest.mark.learning
def test_a_failed_check_on_the_command_line_leaves_no_run_dir_and_the_corrected_rerun_works(tmp_path: Path):
    """Hydra makes its output folder (inside run_dir) before the recipe runs: a config refused removes it too."""
    from tests.test_recipes import TINY

    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = [sys.executable, "-m", "recipes.metaworld_recipe", *TINY, f"run_dir={run_dir}", f"cache_dir={cache}",
            "pretrain.method=bc", "finetune.method=none", "logger.backend=none", "device=cpu"]  # fmt: skip
    bad = subprocess.run([*args, "finetune.best_of_n.expectile=1.5"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode != 0 and "finetune.best_of_n.expectile: need a value in (0.0, 1.0), got 1.5" in bad.stderr
    assert list(tmp_path.iterdir()) == [], "the refused run left files"
    good = subprocess.run(args, cwd=ROOT, capture_output=True, text=True)
    assert good.returncode == 0, good.stderr[-2000:]
    assert (run_dir / "results.json").exists() and (cache / "pretrain").is_dir()


PRESETS = sorted(p for p in CONFIGS.glob("*.yaml") if p.name != "metaworld.yaml")


@pytest.mark.parametrize("path", PRESETS, ids=lambda p: p.stem)
def test_every_preset_composes_and_changes_only_its_own_keys(path: Path):
    """A preset is the recipe's config plus its stated settings: typed and checked like it, nothing else moved."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        base = flat(OmegaConf.to_container(compose(config_name="metaworld"), resolve=False))
        cfg = compose(config_name=path.stem)
    check_config(cfg)
    changed = {k for k, v in flat(OmegaConf.to_container(cfg, resolve=False)).items() if base.get(k) != v}
    assert changed == set(preset(path)), "a preset changes exactly the keys it lists (each to a new value)"


def test_the_robosuite_lift_preset_holds_the_dsrl_settings_chosen_for_it():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        lift = compose(config_name="robosuite_lift")
    assert set(preset(CONFIGS / "robosuite_lift.yaml")) == {
        "run_dir", "cache_dir", "env.task", "env.max_episode_steps", "finetune.dsrl.utd_ratio",
        "finetune.dsrl.alpha_init", "eval.other_actor_episodes"}  # fmt: skip
    assert lift.env.task == "robosuite/lift" and lift.finetune.dsrl.distill_cache is False


@pytest.mark.parametrize("recipe, task", [("metaworld_recipe", "push-v3"), ("robosuite_recipe", "robosuite/lift"),
                                          ("pusht_recipe", "pusht/push-t"),
                                          ("robotics_recipe", "robotics/pointmaze-fork")])  # fmt: skip
def test_every_recipe_entry_point_composes_its_preset(recipe: str, task: str, monkeypatch, capsys):
    """``python -m recipes.<recipe> --cfg job`` prints the composed config of the benchmark's preset (run in this
    process as ``-m`` runs it, so Hydra finds the configs beside the file)."""
    import runpy

    monkeypatch.setattr(sys, "argv", [f"recipes/{recipe}.py", "--cfg", "job"])
    runpy.run_module(f"recipes.{recipe}", run_name="__main__")
    assert OmegaConf.create(capsys.readouterr().out).env.task == task


@pytest.mark.learning
def test_the_device_path_runs_end_to_end(tmp_path: Path, monkeypatch):
    """The wiring of a non-CPU ``device`` (what ``auto`` gives on a GPU), run with the CPU given explicitly.

    Every stage gets ``device=cpu`` instead of ``None``: pretraining and the ensemble fit on their own cache keys
    (and CPU copies of the normalizer for the buffer's transforms), Best-of-N's collector with
    ``policy_device`` / ``env_device``; the run completes with the same pretrained policies' success.
    """
    import json

    import torch

    from postbc import pipeline
    from postbc.distributed import collectors
    from postbc.pipeline import ensemble, finetuning, pretraining
    from tests.test_recipes import TINY, compose_cfg

    base = [*TINY, "pretrain.method=[sigma_bc,postbc]", "finetune.method=best_of_n", "finetune.env_steps=32",
            "eval.points=1", "logger.backend=none", f"cache_dir={tmp_path / 'cache'}"]  # fmt: skip
    plain = pipeline.run(compose_cfg([*base, f"run_dir={tmp_path / 'plain'}"]))
    for module in (ensemble, finetuning, pretraining):
        monkeypatch.setattr(module, "run_device", lambda cfg: torch.device("cpu"))
    built = []
    real = collectors.Collector  # Best-of-N's collector is built by postbc.distributed.make_collector
    monkeypatch.setattr(collectors, "Collector", lambda *a, **kw: built.append(kw) or real(*a, **kw))
    placed = pipeline.run(compose_cfg([*base, f"run_dir={tmp_path / 'placed'}"]))
    assert built and all(kw["policy_device"] == torch.device("cpu") and kw["env_device"] == "cpu" for kw in built)
    keys = [json.loads(p.read_text()) for p in (tmp_path / "cache").glob("*/*/inputs.json")]
    assert sorted(str(k.get("device")) for k in keys if "method" in k) == ["None", "None", "cpu", "cpu"]
    for method in ("sigma_bc", "postbc"):
        assert placed["runs"][method]["0"]["pretrained_success"] == plain["runs"][method]["0"]["pretrained_success"]
