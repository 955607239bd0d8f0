"""The public API: each package's ``__all__`` holds what users need, and the helpers it used to export still
resolve from the package, with a DeprecationWarning naming the module to import them from."""

from __future__ import annotations

import importlib
import warnings

import pytest

PACKAGES = ["postbc", "postbc.data", "postbc.data.formats", "postbc.posterior", "postbc.transforms",
            "postbc.modules", "postbc.losses", "postbc.train", "postbc.envs", "postbc.distributed",
            "postbc.pipeline"]  # fmt: skip
HELPERS = {"edge_pad", "masked_mean", "kmeans", "rng_state", "set_rng_state", "bandit_run", "flatten_chunk",
           "unflatten_chunk", "flatten_pad_mask", "check_finite", "psd_factor", "StackedMLP", "focal_loss",
           "squaredcos_cap_v2_betas", "member_range"}  # fmt: skip
# name -> (package it was exported from, defining module)
MOVED = {
    "edge_pad": ("postbc.losses", "postbc.losses.base"),
    "masked_mean": ("postbc.losses", "postbc.losses.base"),
    "focal_loss": ("postbc.losses", "postbc.losses.bet"),
    "rng_state": ("postbc.train", "postbc.train.checkpoint"),
    "set_rng_state": ("postbc.train", "postbc.train.checkpoint"),
    "ema_decay": ("postbc.train", "postbc.train.pretrain"),
    "warmup_cosine": ("postbc.train", "postbc.train.pretrain"),
    "flatten_chunk": ("postbc.data", "postbc.data.chunks"),
    "unflatten_chunk": ("postbc.data", "postbc.data.chunks"),
    "flatten_pad_mask": ("postbc.data", "postbc.data.chunks"),
    "check_finite": ("postbc.data", "postbc.data.demos"),
    "episode_ids": ("postbc.data", "postbc.data.buffers"),
    "episode_ends": ("postbc.data", "postbc.data.buffers"),
    "StackedMLP": ("postbc.posterior", "postbc.posterior.stacked"),
    "psd_factor": ("postbc.posterior", "postbc.posterior.stacked"),
    "SinusoidalTimeEmbedding": ("postbc.modules", "postbc.modules.backbones"),
    "squaredcos_cap_v2_betas": ("postbc.modules", "postbc.modules.schedules"),
    "ChainDistribution": ("postbc.modules", "postbc.modules.dppo"),
    "member_range": ("postbc.distributed", "postbc.distributed.ddp"),
    "sac_loop": ("postbc.pipeline", "postbc.pipeline.finetuning"),
    "critics": ("postbc.pipeline", "postbc.pipeline.finetuning"),
    "demo_chunk_rows": ("postbc.pipeline", "postbc.pipeline.finetune_data"),
    "with_time_feature": ("postbc.pipeline", "postbc.pipeline.envs"),
    "as_list": ("postbc.pipeline", "postbc.pipeline.config_checks"),
    "file_demo_stage": ("postbc.pipeline", "postbc.pipeline.demos"),
    "RESUME_IGNORED": ("postbc.pipeline", "postbc.pipeline.run_dir"),
}


@pytest.mark.parametrize("package", PACKAGES)
def test_all_holds_no_private_name_and_no_helper(package):
    exported = getattr(importlib.import_module(package), "__all__", [])
    assert [n for n in exported if n.startswith("_")] == []
    assert sorted(HELPERS & set(exported)) == []


@pytest.mark.parametrize("package", PACKAGES)
def test_every_exported_name_resolves_without_a_warning(package):
    module = importlib.import_module(package)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        for name in getattr(module, "__all__", []):
            getattr(module, name)


@pytest.mark.parametrize("name", sorted(MOVED))
def test_a_removed_name_still_resolves_with_a_deprecation_warning(name):
    package, home = MOVED[name]
    module = importlib.import_module(package)
    assert name not in module.__all__
    with pytest.warns(DeprecationWarning, match=rf"{package}\.{name} .*import it from {home}\b"):
        obj = getattr(module, name)
    assert obj is getattr(importlib.import_module(home), name)


def test_from_import_of_a_removed_name_warns_too():
    with pytest.warns(DeprecationWarning, match=r"postbc\.losses\.edge_pad .*postbc\.losses\.base"):
        from postbc.losses import edge_pad
    from postbc.losses.base import edge_pad as home

    assert edge_pad is home


def test_an_unknown_name_is_still_an_attribute_error():
    import postbc.losses

    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        postbc.losses.no_such_name  # noqa: B018


def test_kmeans_stays_the_function_under_its_old_name():
    """``postbc.modules.kmeans`` is the function (its module has the same name), so it is not exported but bound."""
    import postbc.modules
    from postbc.modules.kmeans import kmeans

    assert "kmeans" not in postbc.modules.__all__
    assert postbc.modules.kmeans is kmeans


def test_the_split_modules_keep_their_old_paths():
    """postbc.posterior.ensemble and postbc.data.formats.lerobot were split by responsibility; their public names
    still import from the old modules."""
    from postbc.data.formats import lerobot, lerobot_layout, lerobot_write
    from postbc.posterior import calibration, ensemble, stacked

    for name in ("CALIBRATION_BAND", "FIT_FORMAT_VERSION", "FitReport", "noise_scale_report"):
        assert getattr(ensemble, name) is getattr(calibration, name)
    for name in ("StackedMLP", "psd_factor"):
        assert getattr(ensemble, name) is getattr(stacked, name)
    assert lerobot.write_lerobot is lerobot_write.write_lerobot
    for name in ("VERSIONS", "INFO_PATH", "CHUNKS_SIZE", "DATA_PATHS"):
        assert getattr(lerobot, name) is getattr(lerobot_layout, name)


def test_the_dsrl_modules_keep_their_old_paths():
    """postbc.losses.dsrl and postbc.train.finetune_dsrl were split by responsibility; their public names (and the
    warm-up switch a benchmark imports) still import from the old modules."""
    from postbc.losses import dsrl, dsrl_na
    from postbc.modules import mlp
    from postbc.train import dsrl_policies, dsrl_replay, dsrl_updater
    from postbc.transforms import utils

    finetune_dsrl = importlib.import_module("postbc.train.finetune_dsrl")  # postbc.train.finetune_dsrl: the function

    for name in ("DSRLNALoss", "AGGREGATES"):
        assert getattr(dsrl, name) is getattr(dsrl_na, name)
    assert dsrl.MLP is mlp.MLP and dsrl.find_transform is utils.find_transform
    for name in ("GaussianNoisePolicy", "_BehaviourPolicy"):
        assert getattr(finetune_dsrl, name) is getattr(dsrl_policies, name)
    assert finetune_dsrl.DSRLUpdater is dsrl_updater.DSRLUpdater
    for name in ("make_replay_buffer", "discounted_returns"):
        assert getattr(finetune_dsrl, name) is getattr(dsrl_replay, name)
