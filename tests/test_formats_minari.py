"""Minari datasets in and out of postbc demos: bit-exact round trips, datasets recorded by minari's own
DataCollector around gymnasium envs, and clear errors on unknown, unsupported or damaged datasets.

Every dataset is written under ``tmp_path``; ``MINARI_DATASETS_PATH`` points into ``tmp_path`` too, so nothing
here reads or writes ``~/.minari``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

from postbc.data.demos import DemoFileError
from postbc.data.formats._episodes import DEMO_KEYS, episodes_to_demos
from postbc.data.formats.minari import read_minari, write_minari

minari = pytest.importorskip("minari")  # the `formats` extra
EpisodeBuffer = minari.data_collector.EpisodeBuffer

COMPARED = list(DEMO_KEYS)


@pytest.fixture
def root(tmp_path, monkeypatch):
    """An empty Minari root; the default one points elsewhere in tmp_path (never ~/.minari)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "default-root"))
    path = tmp_path / "minari"
    path.mkdir()
    return path


@pytest.fixture
def collector_ok(monkeypatch):
    """minari's DataCollector needs ``jax.tree_util.tree_map`` (minari[create]); stand in for it if jax is absent."""
    if importlib.util.find_spec("jax") is not None:
        return

    def tree_map(fn, tree, *rest):  # jax's semantics for what DataCollector passes: dicts/lists/tuples, None empty
        if tree is None:
            return None
        if isinstance(tree, dict):
            return {k: tree_map(fn, v, *(r[k] for r in rest)) for k, v in tree.items()}
        if isinstance(tree, (list, tuple)):
            return type(tree)(tree_map(fn, v, *(r[i] for r in rest)) for i, v in enumerate(tree))
        return fn(tree, *rest)

    jax, tree_util = types.ModuleType("jax"), types.ModuleType("jax.tree_util")
    tree_util.tree_map, jax.tree_util = tree_map, tree_util
    monkeypatch.setitem(sys.modules, "jax", jax)
    monkeypatch.setitem(sys.modules, "jax.tree_util", tree_util)


def random_demos(seed=0, lengths=(4, 7, 1, 5), obs_dim=3, act_dim=2, success=True):
    """float32 random demos: mixed terminated/truncated endings, varying lengths, consistent next observations."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i, steps in enumerate(lengths):
        obs = rng.standard_normal((steps + 1, obs_dim)).astype(np.float32)
        ending, never = np.zeros(steps, bool), np.zeros(steps, bool)
        ending[-1] = True
        episode = {
            "observation": obs[:-1],
            "next_observation": obs[1:],
            "action": rng.standard_normal((steps, act_dim)).astype(np.float32),
            "reward": rng.standard_normal(steps).astype(np.float32),
            "terminated": ending if i % 2 == 0 else never,
            "truncated": ending if i % 2 == 1 else never,
        }
        if success:
            episode["success"] = rng.random(steps) < 0.5
        episodes.append(episode)
    return episodes_to_demos(episodes)


def assert_bit_equal(a, b, keys=COMPARED):
    for key in keys:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, (key, x.dtype, y.dtype, x.shape, y.shape)
        if x.dtype == torch.float32:
            x, y = x.view(torch.int32), y.view(torch.int32)
        assert torch.equal(x, y), key


def collect(env, root, dataset_id, episodes, *, seed=0, cut_last_after=None):
    """Record ``episodes`` episodes of a seeded random policy with minari's DataCollector (the last one cut short
    after ``cut_last_after`` steps, if given), then read them back through minari itself."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))  # the collector keeps its buffers in a temporary folder there
        collector = minari.DataCollector(env, record_infos=True)
        collector.action_space.seed(seed)
        for i in range(episodes):
            collector.reset(seed=seed + i)
            for t in range(10_000):
                _, _, terminated, truncated, _ = collector.step(collector.action_space.sample())
                if terminated or truncated or (i == episodes - 1 and t + 1 == cut_last_after):
                    break
        with pytest.warns(UserWarning):  # minari: author, description, ... are None
            collector.create_dataset(dataset_id)
        collector.close()
        return list(minari.load_dataset(dataset_id).iterate_episodes())


def assert_matches_minari(demos, stored, pick=lambda obs: obs):
    lengths = [len(ep.rewards) for ep in stored]
    assert demos.shape[0] == sum(lengths)
    assert demos["episode"].tolist() == [i for i, n in enumerate(lengths) for _ in range(n)]
    assert demos["step_count"][:, 0].tolist() == [t for n in lengths for t in range(n)]
    row = 0
    for ep, n in zip(stored, lengths):
        rows = slice(row, row + n)
        obs = np.asarray(pick(ep.observations), dtype=np.float32).reshape(n + 1, -1)
        np.testing.assert_array_equal(demos["observation"][rows].numpy(), obs[:-1])
        np.testing.assert_array_equal(demos["next", "observation"][rows].numpy(), obs[1:])
        np.testing.assert_array_equal(demos["action"][rows].numpy(), ep.actions.astype(np.float32).reshape(n, -1))
        np.testing.assert_array_equal(demos["next", "reward"][rows, 0].numpy(), ep.rewards.astype(np.float32))
        assert demos["next", "terminated"][rows, 0].tolist() == ep.terminations.tolist()
        assert demos["next", "truncated"][rows, 0].tolist() == ep.truncations.tolist()
        assert demos["next", "done"][rows, 0].tolist() == (ep.terminations | ep.truncations).tolist()
        row += n


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("data_format", ["hdf5", "arrow"])
def test_round_trip_is_bit_exact(root, data_format):
    demos = random_demos()
    assert demos["next", "terminated"].any() and demos["next", "truncated"].any()
    path = write_minari(demos, "postbc/random-v0", root=root, data_format=data_format, author="postbc")
    assert path == root / "postbc/random-v0"
    back = read_minari("postbc/random-v0", root=root)
    assert_bit_equal(back, demos)
    assert sorted(map(str, back.keys(True, True))) == sorted(map(str, demos.keys(True, True)))
    dataset = minari.MinariDataset(path / "data")
    assert dataset.storage.metadata["data_format"] == data_format
    assert dataset.total_episodes == 4 and dataset.total_steps == 17
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # the staging folder is gone


def test_round_trip_with_given_spaces_and_env(root, tmp_path, monkeypatch):
    demos = random_demos(seed=1, obs_dim=3, act_dim=1, success=False)
    demos["action"] = demos["action"].clamp(-2, 2)
    path = write_minari(demos, "pendulum/random-v1", root=root, env_spec_or_id="Pendulum-v1", description="test")
    dataset = minari.MinariDataset(path / "data")
    assert dataset.action_space == gym.make("Pendulum-v1").action_space  # the env's bounds, not the demos' min/max
    assert dataset.recover_environment().spec.id == "Pendulum-v1"
    back = read_minari("pendulum/random-v1", root=root)
    assert ("next", "success") not in back.keys(include_nested=True)
    assert_bit_equal(back, demos, [k for k in COMPARED if k != ("next", "success")])
    # float64 observations and a discrete action space: still exact (float32 -> float64 -> float32)
    discrete = random_demos(seed=2, act_dim=1)
    discrete["action"] = torch.randint(0, 3, (discrete.shape[0], 1), generator=torch.Generator().manual_seed(0)).float()
    float64 = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    write_minari(discrete, "discrete-v0", root=root, observation_space=float64, action_space=gym.spaces.Discrete(3))
    assert_bit_equal(read_minari("discrete-v0", root=root), discrete)
    assert minari.MinariDataset(root / "discrete-v0" / "data").observation_space.dtype == np.float64
    # the variable minari reads was pointed at root only for the calls
    assert os.environ["MINARI_DATASETS_PATH"] == str(tmp_path / "default-root")
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    read_minari("discrete-v0", root=root)
    assert "MINARI_DATASETS_PATH" not in os.environ
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))  # root=None: minari's own default, the variable
    assert_bit_equal(read_minari("discrete-v0"), discrete)
    with pytest.raises(ValueError, match="the demos have no rows"):
        write_minari(discrete[:0], "empty-v0")


def test_overwrite(root):
    write_minari(random_demos(seed=0), "twice-v0", root=root)
    with pytest.raises(DemoFileError, match=r"'twice-v0' already exists at .*overwrite=True"):
        write_minari(random_demos(seed=1), "twice-v0", root=root)
    assert_bit_equal(read_minari("twice-v0", root=root), random_demos(seed=0))
    write_minari(random_demos(seed=1, lengths=(2, 3)), "twice-v0", root=root, overwrite=True)
    assert_bit_equal(read_minari("twice-v0", root=root), random_demos(seed=1, lengths=(2, 3)))
    assert sorted(p.name for p in root.iterdir()) == ["twice-v0"]  # no staging or old copy left
    (root / "mine-v0").mkdir()
    (root / "mine-v0" / "notes.txt").write_text("not a dataset")
    with pytest.raises(DemoFileError, match="not a Minari dataset.*refusing"):
        write_minari(random_demos(), "mine-v0", root=root, overwrite=True)
    assert (root / "mine-v0" / "notes.txt").read_text() == "not a dataset"


def test_writer_rejects_bad_demos_and_arguments(root):
    demos = random_demos()
    broken = demos.clone()
    broken["next", "observation"][5] += 1.0  # episode 1 (rows 4..10), step 1
    with pytest.raises(ValueError, match=r"episode 1: \('next', 'observation'\) at step 1 differs"):
        write_minari(broken, "broken-v0", root=root)
    with pytest.raises(ValueError, match=r"unknown metadata \['autor'\]"):
        write_minari(demos, "broken-v0", root=root, autor="me")
    with pytest.raises(ValueError, match="holds 2 numbers per step, the demos 3"):
        write_minari(demos, "broken-v0", root=root, observation_space=gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match="do not fit the space's dtype int64"):
        write_minari(demos, "broken-v0", root=root, action_space=gym.spaces.MultiDiscrete([3, 3]))
    with pytest.raises(ValueError, match="cannot make env 'NoSuchEnv-v0'"):
        write_minari(demos, "broken-v0", root=root, env_spec_or_id="NoSuchEnv-v0")
    with pytest.raises(ValueError, match="not a Minari dataset id"):
        write_minari(demos, "../escape-v0", root=root)
    assert list(root.iterdir()) == []


# ---------------------------------------------------------------- datasets recorded by minari's DataCollector


def test_reads_a_data_collector_dataset_box_actions(root, collector_ok):
    env = gym.make("Pendulum-v1", max_episode_steps=6)
    stored = collect(env, root, "pendulum/random-v0", 3, cut_last_after=4)
    assert [len(ep.rewards) for ep in stored] == [6, 6, 4]
    demos = read_minari("pendulum/random-v0", root=root)
    assert_matches_minari(demos, stored)
    assert demos["next", "truncated"][:, 0].nonzero()[:, 0].tolist() == [5, 11, 15]  # time limit, time limit, reset
    assert not demos["next", "terminated"].any()
    assert ("next", "success") not in demos.keys(include_nested=True)  # Pendulum's infos are empty


def test_reads_a_data_collector_dataset_terminated_and_truncated(root, collector_ok):
    env = gym.make("CartPole-v1", max_episode_steps=14)
    stored = collect(env, root, "cartpole/random-v0", 5)
    demos = read_minari("cartpole/random-v0", root=root)
    assert_matches_minari(demos, stored)
    ends_terminated = [bool(ep.terminations[-1]) for ep in stored]
    assert any(ends_terminated) and not all(ends_terminated)  # both endings occur (seeded)
    assert demos["action"].shape[1] == 1 and set(demos["action"].unique().tolist()) <= {0.0, 1.0}


class DictPendulum(gym.ObservationWrapper):
    """Pendulum with Dict observations and a per-step ``info["success"]`` (upright)."""

    def __init__(self, env):
        super().__init__(env)
        box = env.observation_space
        self.observation_space = gym.spaces.Dict(
            {"angle": gym.spaces.Box(box.low[:2], box.high[:2]), "velocity": gym.spaces.Box(box.low[2:], box.high[2:])}
        )

    def observation(self, observation):
        return {"angle": observation[:2], "velocity": observation[2:]}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "success": bool(obs["angle"][0] > 0.0)}

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        return obs, {**info, "success": False}


def test_reads_dict_observations_with_observation_keys(root, collector_ok):
    stored = collect(DictPendulum(gym.make("Pendulum-v1", max_episode_steps=5)), root, "pendulum/dict-v0", 3)
    demos = read_minari("pendulum/dict-v0", root=root, observation_keys=["velocity", "angle"])
    assert demos["observation"].shape == (15, 3)
    assert_matches_minari(demos, stored, pick=lambda o: np.concatenate([o["velocity"], o["angle"]], axis=1))
    success = np.concatenate([ep.infos["success"][1:] for ep in stored])  # info of each step, after the reset one
    assert demos["next", "success"][:, 0].tolist() == success.tolist()
    assert success.any() and not success.all()
    assert ("next", "success") not in read_minari(
        "pendulum/dict-v0", root=root, observation_keys=["angle"], success_key=None
    ).keys(include_nested=True)
    with pytest.raises(ValueError, match=r"'pendulum/dict-v0'.*Dict with keys \['angle', 'velocity'\]"):
        read_minari("pendulum/dict-v0", root=root)
    with pytest.raises(ValueError, match=r"observation key 'speed' is not in the Dict observations \['angle'"):
        read_minari("pendulum/dict-v0", root=root, observation_keys=["speed"])


def test_image_observations_are_refused(root):
    image = gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)
    dict_space = gym.spaces.Dict({"pixels": image, "state": gym.spaces.Box(-1.0, 1.0, (2,))})
    rng = np.random.default_rng(0)
    for dataset_id, space, obs in [
        ("images-v0", image, rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8)),
        ("mixed-v0", dict_space, {"pixels": rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8),
                                  "state": rng.random((4, 2)).astype(np.float32)}),
    ]:  # fmt: skip
        buffer = EpisodeBuffer(id=0, observations=obs, actions=np.zeros((3, 1), np.float32), rewards=np.zeros(3),
                               terminations=np.array([False, False, True]), truncations=np.zeros(3, bool))  # fmt: skip
        with pytest.MonkeyPatch.context() as mp, pytest.warns(UserWarning):
            mp.setenv("MINARI_DATASETS_PATH", str(root))
            minari.create_dataset_from_buffers(
                dataset_id, [buffer], observation_space=space, action_space=gym.spaces.Box(-1, 1, (1,))
            )
    with pytest.raises(DemoFileError, match="'images-v0'.*image.*only low-dimensional observations are supported"):
        read_minari("images-v0", root=root)
    with pytest.raises(DemoFileError, match="entry 'pixels' is an image.*only low-dimensional"):
        read_minari("mixed-v0", root=root, observation_keys=["state", "pixels"])
    assert read_minari("mixed-v0", root=root, observation_keys=["state"])["observation"].shape == (3, 2)


# ---------------------------------------------------------------- errors


def test_unknown_dataset_and_missing_root(root, tmp_path):
    write_minari(random_demos(), "ns/one-v0", root=root)
    write_minari(random_demos(), "two-v1", root=root)
    listed = r"no Minari dataset 'ns/three-v0' in .*minari; it holds \['ns/one-v0', 'two-v1'\]"
    with pytest.raises(DemoFileError, match=listed):
        read_minari("ns/three-v0", root=root)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoFileError, match="no Minari dataset 'x-v0' in .*empty; it holds no datasets"):
        read_minari("x-v0", root=tmp_path / "empty")
    with pytest.raises(DemoFileError, match=r"Minari datasets folder .*nowhere does not exist \(reading 'two-v1'\)"):
        read_minari("two-v1", root=tmp_path / "nowhere")
    assert not (tmp_path / "nowhere").exists()  # minari's own lookup would have created it


@pytest.mark.parametrize(
    "data_format, damaged, damage",
    [
        ("hdf5", "data/main_data.hdf5", "truncate"),
        ("hdf5", "data/main_data.hdf5", "garbage"),
        ("hdf5", "data/metadata.json", "garbage"),
        ("hdf5", "data/main_data.hdf5", "delete"),
        ("arrow", "data/1/part-0.arrow", "truncate"),
        ("arrow", "data/metadata.json", "delete"),
    ],
)
def test_damaged_files_name_the_dataset(root, data_format, damaged, damage):
    path = write_minari(random_demos(), "damaged-v0", root=root, data_format=data_format)
    target = path / damaged
    assert target.is_file(), sorted(p.relative_to(path).as_posix() for p in path.rglob("*"))
    data = target.read_bytes()
    if damage == "delete":
        target.unlink()
    else:
        target.write_bytes(data[: len(data) // 2] if damage == "truncate" else b"\x00garbage" * 64)
    with pytest.raises(DemoFileError, match=r"Minari dataset 'damaged-v0' \(.*damaged-v0\)") as info:
        read_minari("damaged-v0", root=root)
    assert target.name in str(info.value)


def test_inconsistent_metadata_is_reported(root):
    path = write_minari(random_demos(), "lying-v0", root=root)
    metadata = json.loads((path / "data" / "metadata.json").read_text())
    metadata["total_episodes"] = 5  # one episode more than the file holds
    (path / "data" / "metadata.json").write_text(json.dumps(metadata))
    with pytest.raises(DemoFileError, match=r"'lying-v0'.*main_data.hdf5"):
        read_minari("lying-v0", root=root)
