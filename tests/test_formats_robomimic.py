"""robomimic HDF5: a bit-exact round trip, the robomimic-layout fixture read right, errors naming the fault."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from postbc import keys
from postbc.data import DemoFileError
from postbc.data.formats._episodes import episodes_to_demos
from postbc.data.formats.robomimic import (
    read_robomimic,
    robomimic_env_args,
    robomimic_observation_keys,
    write_robomimic,
)
from tests.data.make_robomimic_fixture import ENV_ARGS, LENGTHS, MASKS, PATH, arrays

FLAGS = (keys.DONE, keys.TERMINATED, keys.TRUNCATED)
CONTRACT = [keys.OBSERVATION, keys.ACTION, keys.EPISODE, keys.STEP_COUNT, *FLAGS,
            *[(keys.NEXT, k) for k in (keys.OBSERVATION, keys.REWARD, *FLAGS)]]  # fmt: skip


def random_demos(seed: int = 0, with_success: bool = True):
    """Five episodes of 1-9 steps, float32 values, ending terminated, truncated or neither."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i, steps in enumerate(rng.integers(1, 10, size=5)):
        end = np.zeros(steps, dtype=bool)
        ep = {"observation": rng.normal(size=(steps, 6)).astype(np.float32),
              "next_observation": rng.normal(size=(steps, 6)).astype(np.float32),
              "action": rng.uniform(-1, 1, size=(steps, 3)).astype(np.float32),
              "reward": rng.normal(size=steps).astype(np.float32),
              "terminated": end.copy(), "truncated": end.copy()}  # fmt: skip
        if i % 3 == 0:
            ep["terminated"][-1] = True
        elif i % 3 == 1:
            ep["truncated"][-1] = True
        if with_success:
            ep["success"] = rng.random(steps) < 0.3
        episodes.append(ep)
    return episodes_to_demos(episodes)


def assert_same(a, b, names):
    for key in names:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, (key, x.dtype, y.dtype, x.shape, y.shape)
        assert torch.equal(x, y), key


@pytest.mark.parametrize("with_success", [True, False])
def test_round_trip_is_bit_exact(tmp_path: Path, with_success: bool):
    demos = random_demos(with_success=with_success)
    path = write_robomimic(demos, tmp_path / "d.hdf5", observation_keys={"robot0_eef_pos": 3, "object": 3},
                           env_args=ENV_ARGS, filter_keys={"train": [0, 2, 4]})  # fmt: skip
    back = read_robomimic(path, observation_keys=["robot0_eef_pos", "object"])
    names = CONTRACT + ([(keys.NEXT, keys.SUCCESS)] if with_success else [])
    assert set(back.keys(True, True)) == set(names)
    assert_same(back, demos, names)
    assert robomimic_env_args(path) == ENV_ARGS
    train = read_robomimic(path, observation_keys=["robot0_eef_pos", "object"], filter_key="train")
    rows = torch.isin(demos[keys.EPISODE], torch.tensor([0, 2, 4]))
    assert torch.equal(train[keys.ACTION], demos[keys.ACTION][rows])
    assert train[keys.EPISODE].unique().tolist() == [0, 1, 2]  # renumbered in file order


def test_round_trip_of_recorded_meta_world_demos(tmp_path: Path):
    """Demos as collect_demos writes them (extra env columns dropped, the contract's keys kept bit for bit)."""
    from torchrl.envs import StepCounter

    from postbc.data import collect_demos
    from postbc.envs import make_env, make_expert

    env = make_env("metaworld/reach-v3", seed=0, configs="demo")
    env.append_transform(StepCounter(max_steps=30, step_count_key="episode_steps"))
    demos = collect_demos(env, make_expert("metaworld/reach-v3", noise_std=0.1, seed=0), 2, progress=False)
    back = read_robomimic(write_robomimic(demos, tmp_path / "mw.hdf5"))
    assert_same(back, demos, CONTRACT + [(keys.NEXT, keys.SUCCESS)])


def test_reads_the_robomimic_layout_fixture():
    """The checked-in file (h5py, robomimic's layout, float64, an image key, masks) read value for value."""
    assert robomimic_observation_keys(PATH) == {"object": [10], "robot0_eef_pos": [3]}
    demos = read_robomimic(PATH, observation_keys=["robot0_eef_pos", "object"], success_from_rewards=True)
    assert demos.shape[0] == sum(LENGTHS) and demos[keys.EPISODE].unique().tolist() == [0, 1, 2]
    start = 0
    for i, steps in enumerate(LENGTHS):
        a, rows = arrays(i, steps), slice(start, start + steps)
        obs = np.concatenate([a["robot0_eef_pos"], a["object"]], -1)  # (T + 1, 13)
        np.testing.assert_array_equal(demos[keys.OBSERVATION][rows].numpy(), obs[:-1].astype(np.float32))
        np.testing.assert_array_equal(demos[keys.NEXT, keys.OBSERVATION][rows].numpy(), obs[1:].astype(np.float32))
        np.testing.assert_array_equal(demos[keys.ACTION][rows].numpy(), a["actions"].astype(np.float32))
        assert demos[keys.STEP_COUNT][rows, 0].tolist() == list(range(steps))
        assert demos[keys.NEXT, keys.TERMINATED][rows, 0].tolist() == [False] * (steps - 1) + [True]
        assert demos[keys.NEXT, keys.SUCCESS][rows, 0].tolist() == [False] * (steps - 1) + [True]
        assert not demos[keys.NEXT, keys.TRUNCATED][rows].any()
        start += steps
    assert demos[keys.OBSERVATION].dtype == torch.float32 and demos[keys.ACTION].shape[-1] == 7
    default = read_robomimic(PATH)  # every low-dimensional key, sorted: object then robot0_eef_pos
    first_object = arrays(0, 4)["object"][:-1].astype(np.float32)  # (4, 10)
    np.testing.assert_array_equal(default[keys.OBSERVATION][:4, :10].numpy(), first_object)
    assert (keys.NEXT, keys.SUCCESS) not in default.keys(True)
    for name, members in MASKS.items():
        subset = read_robomimic(PATH, filter_key=name)
        assert subset.shape[0] == sum(LENGTHS[int(m[5:])] for m in members), name
    assert robomimic_env_args(PATH)["env_name"] == "Lift"


def _copy(tmp_path: Path) -> Path:
    return Path(shutil.copy(PATH, tmp_path / "copy.hdf5"))


def _edit(path: Path, fn) -> Path:
    with h5py.File(path, "a") as f:
        fn(f)
    return path


def _replace(path: Path, key: str, data) -> Path:
    def swap(f):
        del f[key]
        f.create_dataset(key, data=data)

    return _edit(path, swap)


@pytest.mark.parametrize(
    "case, make, message",
    [
        ("missing file", lambda p: p.parent / "none.hdf5", "no such file"),
        ("truncated file", lambda p: (p.write_bytes(p.read_bytes()[: 6000]), p)[1], "not a readable HDF5 file"),
        ("not HDF5", lambda p: (p.write_text("demos"), p)[1], "not a readable HDF5 file"),
        ("no data group", lambda p: _edit(p, lambda f: f.move("data", "other")), "no 'data' group"),
        ("no next_obs", lambda p: _edit(p, lambda f: f.__delitem__("data/demo_1/next_obs")),
         "data/demo_1 has no 'next_obs' group"),
        ("missing obs key", lambda p: _edit(p, lambda f: f.__delitem__("data/demo_2/obs/object")),
         "/data/demo_2/obs has no 'object'"),
        ("num_samples disagrees", lambda p: _edit(p, lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 9)),
         "/data/demo_0/actions has 4 rows, num_samples 9"),
        ("ragged obs", lambda p: _replace(p, "data/demo_1/obs/object", np.zeros((5, 10))),
         "/data/demo_1/obs/object has shape (5, 10), expected 6 rows"),
        ("wrong dtype", lambda p: _replace(p, "data/demo_0/rewards", np.array([b"x"] * 4)),
         "/data/demo_0/rewards has dtype |S1, expected numbers"),
        ("total disagrees", lambda p: _edit(p, lambda f: f["data"].attrs.__setitem__("total", 99)),
         "data attrs total = 99, but the demos hold 15 samples"),
        ("NaN action", lambda p: _edit(p, lambda f: f["data/demo_2/actions"].__setitem__((1, 0), np.nan)),
         "'action' holds non-finite values (first at row 11)"),
    ],
)
def test_malformed_files_name_the_file_and_key(tmp_path: Path, case: str, make, message: str):
    path = make(_copy(tmp_path))
    with pytest.raises(DemoFileError) as err:
        read_robomimic(path, observation_keys=["robot0_eef_pos", "object"])
    assert message in str(err.value) and str(path) in str(err.value), (case, str(err.value))


def test_unsupported_requests_say_what_is_supported(tmp_path: Path):
    with pytest.raises(DemoFileError, match=r"agentview_image is an image \(4, 4, 3\); postbc reads low-dimensional"):
        read_robomimic(PATH, observation_keys=["robot0_eef_pos", "agentview_image"])
    with pytest.raises(DemoFileError, match=r"no filter key 'mask/worse' \(filter keys: \['better', 'okay', 'train'"):
        read_robomimic(PATH, filter_key="worse")
    demos = random_demos()
    with pytest.raises(ValueError, match=r"widths \{'a': 2\} sum to 2, the observation has 6 columns"):
        write_robomimic(demos, tmp_path / "x.hdf5", observation_keys={"a": 2})
    path = write_robomimic(demos, tmp_path / "x.hdf5")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_robomimic(demos, path)
    assert write_robomimic(demos, path, overwrite=True) == path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.hdf5"]  # no temporary left behind


@pytest.mark.learning  # an end-to-end recipe run (demos, ensemble, two pretrainings)
def test_recipe_trains_bc_and_postbc_from_a_robomimic_file_of_meta_world_demos(tmp_path: Path):
    """``demos.source``: the recipe reads a robomimic-layout file (obs split into named keys), draws
    ``demos.num`` of its episodes per seed, pretrains BC and PostBC on them and evaluates on ``env.task``."""
    from postbc import pipeline
    from postbc.data import load_demos
    from postbc.pipeline import StageCache
    from tests.test_recipes import TINY, compose_cfg

    base = [*TINY, "env.task=reach-v3", "env.max_episode_steps=40"]
    expert = pipeline.demo_stage(pipeline.check_config(compose_cfg([*base, "demos.num=3"])), 0,
                               StageCache(tmp_path / "expert_cache"))  # fmt: skip
    split = {"robot0_eef_pos": 3, "robot0_gripper_qpos": 1, "object": 35}  # Meta-World's 39 columns, named
    path = write_robomimic(expert, tmp_path / "reach.hdf5", observation_keys=split, env_args={"env_name": "reach-v3"})
    cache = tmp_path / "cache"
    cfg = compose_cfg([*base, f"demos.source={path}", f"demos.observation_keys=[{','.join(split)}]",
                       f"cache_dir={cache}", f"run_dir={tmp_path / 'run'}", "pretrain.method=[bc,postbc]",
                       "finetune.method=none"])  # fmt: skip
    out = pipeline.run(cfg)
    assert {r["method"] for r in out["summary"]} == {"bc", "postbc"}
    row = out["runs"]["postbc"]["0"]
    assert row["num_demos"] == 2 and out["runs"]["bc"]["0"]["demo_transitions"] == row["demo_transitions"]  # paired
    (entry,) = [d for d in (cache / "demos").iterdir() if (d / "DONE").exists()]
    drawn = load_demos(entry / "demos")
    assert row["demo_transitions"] == drawn.shape[0]
    order = torch.randperm(3, generator=torch.Generator().manual_seed(0))[:2].tolist()  # seed 0's 2 of 3 episodes
    for new, old in enumerate(order):
        rows = expert[keys.EPISODE] == old
        assert torch.equal(drawn[keys.OBSERVATION][drawn[keys.EPISODE] == new], expert[keys.OBSERVATION][rows])
        assert torch.equal(drawn[keys.ACTION][drawn[keys.EPISODE] == new], expert[keys.ACTION][rows])
    wrong = [*base, f"demos.source={path}", "demos.observation_keys=[object]", f"cache_dir={cache}",
             f"run_dir={tmp_path / 'run2'}", "finetune.method=none"]  # fmt: skip
    with pytest.raises(ValueError, match=r"sizes \{'observation': 35, 'action': 4\}, but env.task metaworld/reach-v3"):
        pipeline.run(compose_cfg(wrong))


def test_stages_after_a_file_draw_are_keyed_by_what_was_drawn(tmp_path: Path):
    """Two filter keys of one file give two pretrained policies and two ensembles, not one reused."""
    from postbc import pipeline
    from postbc.pipeline import StageCache
    from tests.test_recipes import TINY, compose_cfg

    base = [*TINY, "env.task=reach-v3", "env.max_episode_steps=40"]
    expert = pipeline.demo_stage(pipeline.check_config(compose_cfg([*base, "demos.num=4"])), 0,
                               StageCache(tmp_path / "expert_cache"))  # fmt: skip
    split = {"robot0_eef_pos": 3, "robot0_gripper_qpos": 1, "object": 35}
    path = write_robomimic(expert, tmp_path / "reach.hdf5", observation_keys=split, env_args={"env_name": "reach-v3"},
                           filter_keys={"first": [0, 1], "last": [2, 3]})  # fmt: skip
    keyed = {}
    for key in ("first", "last"):
        cfg = compose_cfg([*base, f"demos.source={path}", f"demos.observation_keys=[{','.join(split)}]",
                           f"demos.filter_key={key}", "demos.num=2"])  # fmt: skip
        keyed[key] = (pipeline.pretrain_inputs(cfg, "postbc", 0), pipeline.ensemble_inputs(cfg, 0))
        assert keyed[key][0]["demos"]["filter_key"] == key
        assert pipeline.pretrain_inputs(cfg, "postbc", 0) == keyed[key][0]  # the same draw hits the same entry
    assert keyed["first"][0] != keyed["last"][0] and keyed["first"][1] != keyed["last"][1]
    cfg = compose_cfg([*base, f"demos.source={path}", f"demos.observation_keys=[{','.join(split)}]", "demos.num=2"])
    before = pipeline.pretrain_inputs(cfg, "bc", 0)
    write_robomimic(expert, path, observation_keys=split, env_args={"env_name": "reach-v3"}, overwrite=True,
                    filter_keys={"first": [1, 0], "last": [3, 2]})  # fmt: skip
    assert pipeline.pretrain_inputs(cfg, "bc", 0) != before  # the file changed: its fingerprint is in the key

