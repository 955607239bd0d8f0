"""The recipe's config: the YAML and the schema hold the same keys, and every YAML setting carries its doc."""

from __future__ import annotations

import re
from pathlib import Path

from omegaconf import OmegaConf

from postbc.pipeline import RecipeConfig

YAML = Path(__file__).resolve().parent.parent / "recipes" / "configs" / "metaworld.yaml"


def leaf_keys(node, prefix=""):
    """Dotted keys of a config's leaves (a dict-valued entry is a group, anything else a leaf)."""
    keys = set()
    for key, value in node.items():
        full = f"{prefix}{key}"
        keys |= leaf_keys(value, full + ".") if isinstance(value, dict) else {full}
    return keys


def test_every_yaml_key_is_in_the_schema_and_every_schema_field_in_the_yaml():
    yaml = OmegaConf.to_container(OmegaConf.load(YAML), resolve=False)
    schema = OmegaConf.to_container(OmegaConf.structured(RecipeConfig), resolve=False)
    yaml.pop("hydra", None)  # Hydra's own settings (the run directory), not the recipe's
    in_yaml, in_schema = leaf_keys(yaml), leaf_keys(schema)
    assert in_yaml - in_schema == set(), "YAML keys the schema does not type"
    assert in_schema - in_yaml == set(), "schema fields the YAML does not set (and document)"


def test_every_yaml_setting_has_a_doc_comment():
    undocumented, checked = [], 0
    for number, line in enumerate(YAML.read_text().splitlines(), 1):
        m = re.match(r"^(\s*)([A-Za-z_][\w]*):\s*(\S.*)?$", line)
        if m is None or not (m.group(3) or "").strip() or m.group(3).lstrip().startswith("#"):
            continue  # not a key, or a group header (its value is the block below)
        checked += 1
        if not re.search(r"\s#\s*\S", m.group(3)):
            undocumented.append(f"line {number}: {line.strip()}")
    assert checked > 80, f"only {checked} settings read: the pattern no longer matches the YAML's layout"
    assert undocumented == [], undocumented


def test_the_robosuite_lift_preset_composes_and_changes_only_its_own_keys():
    """The preset is the recipe's config plus its stated settings: typed and checked like it, nothing else moved."""
    from hydra import compose, initialize_config_dir

    from postbc.pipeline import check_config

    with initialize_config_dir(config_dir=str(YAML.parent), version_base=None):
        base = OmegaConf.to_container(compose(config_name="metaworld"), resolve=False)
        preset = compose(config_name="robosuite_lift")
    check_config(preset)
    def flat(node, prefix=""):
        out = {}
        for k, v in node.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    changed = {k for k, v in flat(OmegaConf.to_container(preset, resolve=False)).items() if flat(base).get(k) != v}
    assert changed == {"run_dir", "cache_dir", "env.task", "env.max_episode_steps", "finetune.dsrl.utd_ratio",
                       "finetune.dsrl.alpha_init", "eval.other_actor_episodes"}
    assert preset.env.task == "robosuite/lift" and preset.finetune.dsrl.distill_cache is False
