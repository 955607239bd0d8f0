"""LeRobot datasets (v2.1, v3.0): bit-exact round trip, hand-written foreign datasets, clear errors on bad input."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from postbc.data.demos import DemoFileError
from postbc.data.formats import lerobot as lerobot_module
from postbc.data.formats._episodes import DEMO_KEYS, episodes_to_demos
from postbc.data.formats.lerobot import read_lerobot, write_lerobot

VERSIONS = ("v2.1", "v3.0")
KEYS = list(DEMO_KEYS)


def make_demos(seed: int = 0, success: bool = True):
    """Four episodes of lengths 1, 4, 2, 5 ending terminated, truncated, neither and both."""
    rng = np.random.default_rng(seed)
    episodes = []
    for steps, ending in zip([1, 4, 2, 5], ["terminated", "truncated", "neither", "both"]):
        terminated, truncated = np.zeros(steps, bool), np.zeros(steps, bool)
        terminated[-1] = ending in ("terminated", "both")
        truncated[-1] = ending in ("truncated", "both")
        episode = {
            "observation": rng.standard_normal((steps, 3)).astype(np.float32),
            "next_observation": rng.standard_normal((steps, 3)).astype(np.float32),  # not obs[t + 1]: kept anyway
            "action": rng.standard_normal((steps, 2)).astype(np.float32),
            "reward": rng.standard_normal(steps).astype(np.float32),
            "terminated": terminated,
            "truncated": truncated,
        }
        if success:
            episode["success"] = rng.random(steps) < 0.5
        episodes.append(episode)
    # values a lossy path would change: -0.0, a subnormal, the float32 extremes
    episodes[1]["observation"][0] = [-0.0, np.float32(1e-45), np.finfo(np.float32).max]
    episodes[3]["action"][2] = [np.finfo(np.float32).tiny, -np.finfo(np.float32).max]
    return episodes_to_demos(episodes)


def assert_bit_equal(actual: torch.Tensor, expected: torch.Tensor, key) -> None:
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, (key, actual.dtype, actual.shape)
    if expected.is_floating_point():
        actual, expected = actual.view(torch.int32), expected.view(torch.int32)
    assert torch.equal(actual, expected), key


# --- round trip ----------------------------------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("success", [True, False])
def test_round_trip_is_bit_exact(tmp_path, version, success):
    demos = make_demos(seed=1, success=success)
    root = write_lerobot(demos, tmp_path / "ds", codebase_version=version, fps=20, task="stack", robot_type="toy")
    back = read_lerobot(root)
    keys = [k for k in KEYS if success or k != ("next", "success")]
    assert set(back.keys(include_nested=True, leaves_only=True)) == set(
        demos.keys(include_nested=True, leaves_only=True)
    )
    for key in keys:
        assert_bit_equal(back.get(key), demos.get(key), key)
    assert back["next", "terminated"].reshape(-1)[[0, 4, 6, 11]].tolist() == [True, False, False, True]
    assert back["next", "truncated"].reshape(-1)[[0, 4, 6, 11]].tolist() == [False, True, False, True]


@pytest.mark.parametrize("version", VERSIONS)
def test_written_layout_follows_lerobot(tmp_path, version):
    demos = make_demos()
    root = write_lerobot(demos, tmp_path / "ds", codebase_version=version, fps=20, task="stack", robot_type="toy")
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == version and info["fps"] == 20 and info["robot_type"] == "toy"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (4, 12, 1)
    assert info["data_path"] == lerobot_module.DATA_PATHS[version] and info["video_path"] is None
    features = info["features"]
    assert features["observation.state"]["dtype"] == "float32" and features["observation.state"]["shape"] == [3]
    assert features["action"]["shape"] == [2] and features["next.done"] == {
        "dtype": "bool",
        "shape": [1],
        "names": None,
    }
    for name, dtype in [("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64")]:
        assert features[name] == {"dtype": dtype, "shape": [1], "names": None}
    meta = root / "meta"
    if version == "v2.1":
        data_files = sorted(root.glob("data/*/*.parquet"))
        assert [p.relative_to(root).as_posix() for p in data_files] == [
            f"data/chunk-000/episode_{i:06d}.parquet" for i in range(4)
        ]
        episodes = [json.loads(line) for line in (meta / "episodes.jsonl").read_text().splitlines()]
        assert episodes[1] == {"episode_index": 1, "tasks": ["stack"], "length": 4}
        stats = [json.loads(line) for line in (meta / "episodes_stats.jsonl").read_text().splitlines()]
        assert stats[3]["episode_index"] == 3 and stats[3]["stats"]["action"]["count"] == [5]
        assert set(stats[0]["stats"]["observation.state"]) == {"min", "max", "mean", "std", "count"}
        assert [json.loads(line) for line in (meta / "tasks.jsonl").read_text().splitlines()] == [
            {"task_index": 0, "task": "stack"}
        ]
        assert info["total_chunks"] == 1 and info["chunks_size"] == 1000
    else:
        data_files = [root / "data/chunk-000/file-000.parquet"]
        assert sorted(p.relative_to(root).as_posix() for p in root.glob("data/*/*.parquet")) == [
            "data/chunk-000/file-000.parquet"
        ]
        episodes = pq.read_table(meta / "episodes/chunk-000/file-000.parquet").to_pylist()
        assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 1), (1, 5), (5, 7), (7, 12)]
        assert episodes[2]["tasks"] == ["stack"] and episodes[2]["data/file_index"] == 0
        assert episodes[3]["stats/action/count"] == [5] and len(episodes[3]["stats/observation.state/mean"]) == 3
        tasks = pq.read_table(meta / "tasks.parquet")
        assert tasks.to_pylist() == [{"task_index": 0, "task": "stack"}]
        assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas: index "task"
        stats = json.loads((meta / "stats.json").read_text())
        np.testing.assert_allclose(stats["action"]["mean"], demos["action"].double().mean(0).numpy())
        assert "total_chunks" not in info and info["data_files_size_in_mb"] == 100
    table = pq.read_table(data_files[-1])
    schema = table.schema
    assert schema.field("observation.state").type == pa.list_(pa.float32(), 3)
    assert schema.field("action").type == pa.list_(pa.float32(), 2)
    assert schema.field("timestamp").type == pa.float32() and schema.field("index").type == pa.int64()
    assert schema.field("next.done").type == pa.bool_() and schema.field("next.reward").type == pa.float32()
    assert set(schema.names) == set(features)  # every column declared, every declared feature a column
    frames = table.column("frame_index").to_numpy()
    np.testing.assert_array_equal(table.column("timestamp").to_numpy(), (frames / 20).astype(np.float32))
    assert table.column("timestamp").to_pylist()[-3:] == [0.10000000149011612, 0.15000000596046448, 0.20000000298023224]
    assert table.column("index").to_pylist()[0] == (7 if version == "v2.1" else 0)  # global frame index


def test_written_columns_map_onto_torchrl_keys(tmp_path):
    from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict

    demos = make_demos()
    root = write_lerobot(demos, tmp_path / "ds", codebase_version="v3.0")
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    columns = {}
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(column.type):
            array = column.flatten().to_numpy().reshape(len(column), column.type.list_size)
        else:
            array = column.to_numpy(zero_copy_only=False)
        columns[name] = torch.from_numpy(array.copy())
    td = lerobot_columns_to_tensordict(columns)
    assert_bit_equal(td["observation", "state"], demos["observation"], "observation.state")
    assert_bit_equal(td["action"], demos["action"], "action")
    assert_bit_equal(td["next", "reward"], demos["next", "reward"], "next.reward")
    assert_bit_equal(td["next", "done"], demos["next", "done"], "next.done")
    assert td["episode"].tolist() == demos["episode"].tolist()


def test_module_imports_without_pyarrow():
    tree = ast.parse(Path(lerobot_module.__file__).read_text())
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    names = [a.name for n in top if isinstance(n, ast.Import) for a in n.names]
    names += [n.module for n in top if isinstance(n, ast.ImportFrom)]
    assert not [n for n in names if n and n.split(".")[0] == "pyarrow"]


# --- foreign datasets, written with pyarrow as LeRobot's own writer lays them out -------------------


def _vector(values: np.ndarray, fixed: bool = True) -> pa.Array:
    flat = pa.array(values.reshape(-1))
    if fixed:
        return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
    offsets = pa.array(np.arange(0, values.size + 1, values.shape[1], dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, flat)


def _video(shape=(8, 8, 3)):
    return {
        "dtype": "video",
        "shape": list(shape),
        "names": ["height", "width", "channels"],
        "info": {"video.fps": 30.0, "video.codec": "av1", "video.pix_fmt": "yuv420p", "has_audio": False},
    }


def _default_features():
    return {
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def _bookkeeping(episode: int, steps: int, start: int, fps: int) -> dict[str, pa.Array]:
    frames = np.arange(steps)
    return {
        "timestamp": pa.array((frames / fps).astype(np.float32)),
        "frame_index": pa.array(frames.astype(np.int64)),
        "episode_index": pa.array(np.full(steps, episode, dtype=np.int64)),
        "index": pa.array(np.arange(start, start + steps, dtype=np.int64)),
        "task_index": pa.array(np.zeros(steps, dtype=np.int64)),
    }


def write_foreign_v21(root: Path) -> dict[str, list[np.ndarray]]:
    """Two episodes (4 and 3 frames) as LeRobot v2.1 writes them: one parquet file per episode, jsonl metadata.

    Has a video feature (no parquet column: frames live in MP4s) and an image feature (PNG bytes in the
    parquet, as a struct column), both to be ignored; the action is a variable-length list column (older
    `datasets` writers), the environment state float64; episode 1's rows are stored out of order.
    """
    rng = np.random.default_rng(7)
    fps, lengths = 30, [4, 3]
    features = {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        "observation.environment_state": {"dtype": "float64", "shape": [3], "names": None},
        "observation.images.top": _video(),
        "observation.images.wrist": {"dtype": "image", "shape": [4, 4, 3], "names": ["height", "width", "channel"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["vx", "vy"]},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        **_default_features(),
    }
    truth: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "env", "action", "reward", "done", "success")}
    start = 0
    for episode, steps in enumerate(lengths):
        state = rng.standard_normal((steps, 2)).astype(np.float32)
        env = rng.standard_normal((steps, 3))
        action = rng.standard_normal((steps, 2)).astype(np.float32)
        reward = rng.standard_normal(steps).astype(np.float32)
        done = np.zeros(steps, bool)
        done[-1] = episode == 0  # episode 0 ends by the task, episode 1 is cut (no done)
        success = np.zeros(steps, bool)
        success[-1] = episode == 0
        for key, value in zip(truth, (state, env, action, reward, done, success)):
            truth[key].append(value)
        images = pa.array(
            [{"bytes": b"\x89PNG fake", "path": f"frame_{i:06d}.png"} for i in range(steps)],
            pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
        )
        table = pa.table(
            {
                "observation.state": _vector(state),
                "observation.environment_state": _vector(env),
                "observation.images.wrist": images,
                "action": _vector(action, fixed=False),
                "next.reward": pa.array(reward),
                "next.done": pa.array(done),
                "next.success": pa.array(success),
                **_bookkeeping(episode, steps, start, fps),
            }
        )
        if episode == 1:
            table = table.take(pa.array([2, 0, 1]))
        path = root / f"data/chunk-000/episode_{episode:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        start += steps
    meta = root / "meta"
    meta.mkdir()
    info = {
        "codebase_version": "v2.1",
        "robot_type": "koch",
        "total_episodes": 2,
        "total_frames": 7,
        "total_tasks": 1,
        "total_videos": 2,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": "0:2"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": i, "tasks": ["push the T"], "length": t}) + "\n" for i, t in enumerate(lengths)
        )
    )
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push the T"}) + "\n")
    stats = {"action": {"min": [0.0, 0.0], "max": [1.0, 1.0], "mean": [0.5, 0.5], "std": [0.1, 0.1], "count": [4]}}
    (meta / "episodes_stats.jsonl").write_text(
        "".join(json.dumps({"episode_index": i, "stats": stats}) + "\n" for i in range(2))
    )
    return truth


def write_foreign_v30(root: Path) -> dict[str, list[np.ndarray]]:
    """Three episodes (2, 3, 4 frames) as LeRobot v3.0 writes them, spread over two data and two episode files.

    Episodes 0 and 1 share data/chunk-000/file-000.parquet, episode 2 is in file-001; the episode table has
    LeRobot's video and stats columns; a video feature is declared; a gripper feature of shape [1] is a
    scalar column; there is no next.done.
    """
    rng = np.random.default_rng(11)
    fps, lengths, files = 10, [2, 3, 4], [0, 0, 1]
    features = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": None},
        "observation.gripper": {"dtype": "float32", "shape": [1], "names": None},
        "observation.images.top": _video(),
        "action": {"dtype": "float32", "shape": [2], "names": None},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        **_default_features(),
    }
    truth: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "gripper", "action", "reward")}
    tables: dict[int, list[pa.Table]] = {0: [], 1: []}
    episode_rows = []
    start = 0
    for episode, (steps, file) in enumerate(zip(lengths, files)):
        values = (
            rng.standard_normal((steps, 3)).astype(np.float32),
            rng.standard_normal(steps).astype(np.float32),
            rng.standard_normal((steps, 2)).astype(np.float32),
            rng.standard_normal(steps).astype(np.float32),
        )
        for key, value in zip(truth, values):
            truth[key].append(value)
        state, gripper, action, reward = values
        tables[file].append(
            pa.table(
                {
                    "observation.state": _vector(state),
                    "observation.gripper": pa.array(gripper),
                    "action": _vector(action),
                    "next.reward": pa.array(reward),
                    **_bookkeeping(episode, steps, start, fps),
                }
            )
        )
        row = {
            "episode_index": episode,
            "tasks": ["open the drawer"],
            "length": steps,
            "data/chunk_index": 0,
            "data/file_index": file,
            "dataset_from_index": start,
            "dataset_to_index": start + steps,
            "videos/observation.images.top/chunk_index": 0,
            "videos/observation.images.top/file_index": 0,
            "videos/observation.images.top/from_timestamp": start / fps,
            "videos/observation.images.top/to_timestamp": (start + steps) / fps,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": min(episode, 1),
            "stats/action/min": action.min(0).astype(np.float64).tolist(),
            "stats/action/max": action.max(0).astype(np.float64).tolist(),
            "stats/action/count": [steps],
        }
        episode_rows.append(row)
        start += steps
    for file, parts in tables.items():
        path = root / f"data/chunk-000/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(parts), path)
    meta = root / "meta"
    for file, rows in ((0, episode_rows[:2]), (1, episode_rows[2:])):
        path = meta / f"episodes/chunk-000/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)
    pq.write_table(
        pa.table({"task_index": pa.array([0], pa.int64()), "task": ["open the drawer"]}), meta / "tasks.parquet"
    )
    info = {
        "codebase_version": "v3.0",
        "robot_type": "so100",
        "total_episodes": 3,
        "total_frames": 9,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": "0:3"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps({"action": {"mean": [0.0, 0.0], "std": [1.0, 1.0]}}))
    return truth


def shifted(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([np.concatenate([p[1:], p[-1:]]) for p in parts])


def test_reads_foreign_v21(tmp_path):
    truth = write_foreign_v21(tmp_path)
    demos = read_lerobot(tmp_path)
    assert demos.shape == (7,)
    assert demos["episode"].tolist() == [0] * 4 + [1] * 3
    assert demos["step_count"].reshape(-1).tolist() == [0, 1, 2, 3, 0, 1, 2]
    state = np.concatenate(truth["state"])
    np.testing.assert_array_equal(demos["observation"].numpy(), state)
    np.testing.assert_array_equal(demos["next", "observation"].numpy(), shifted(truth["state"]))  # last repeats
    np.testing.assert_array_equal(demos["action"].numpy(), np.concatenate(truth["action"]))
    np.testing.assert_array_equal(demos["next", "reward"].numpy()[:, 0], np.concatenate(truth["reward"]))
    assert demos["next", "terminated"].reshape(-1).tolist() == [False, False, False, True, False, False, False]
    assert demos["next", "truncated"].reshape(-1).tolist() == [False, False, False, False, False, False, True]
    assert demos["next", "done"].reshape(-1).tolist() == [False, False, False, True, False, False, True]
    assert demos["next", "success"].reshape(-1).tolist() == np.concatenate(truth["success"]).tolist()

    both = read_lerobot(tmp_path, observation_keys=["observation.state", "observation.environment_state"])
    expected = np.concatenate([state, np.concatenate(truth["env"]).astype(np.float32)], axis=1)
    assert both["observation"].shape == (7, 5) and both["observation"].dtype == torch.float32
    np.testing.assert_array_equal(both["observation"].numpy(), expected)

    bare = read_lerobot(tmp_path, reward_key=None, success_key=None, done_key=None)
    assert ("next", "success") not in bare.keys(include_nested=True)
    assert not bare["next", "reward"].any() and not bare["next", "terminated"].any()
    assert bare["next", "truncated"].reshape(-1).tolist() == [False, False, False, True, False, False, True]


def test_reads_foreign_v30(tmp_path):
    truth = write_foreign_v30(tmp_path)
    demos = read_lerobot(tmp_path, observation_keys=("observation.state", "observation.gripper"))
    assert demos.shape == (9,)
    assert demos["episode"].tolist() == [0, 0, 1, 1, 1, 2, 2, 2, 2]
    observation = np.concatenate(
        [np.concatenate([s, g[:, None]], axis=1) for s, g in zip(truth["state"], truth["gripper"])]
    )
    np.testing.assert_array_equal(demos["observation"].numpy(), observation)
    np.testing.assert_array_equal(demos["next", "observation"].numpy(), shifted(np.split(observation, [2, 5])))
    np.testing.assert_array_equal(demos["action"].numpy(), np.concatenate(truth["action"]))
    np.testing.assert_array_equal(demos["next", "reward"].numpy()[:, 0], np.concatenate(truth["reward"]))
    ends = [False, True, False, False, True, False, False, False, True]
    assert demos["next", "truncated"].reshape(-1).tolist() == ends  # no next.done: every episode is cut
    assert not demos["next", "terminated"].any()
    assert ("next", "success") not in demos.keys(include_nested=True)


# --- malformed inputs ----------------------------------------------------------------------------


def test_missing_info_json(tmp_path):
    write_foreign_v21(tmp_path)
    (tmp_path / "meta/info.json").unlink()
    with pytest.raises(DemoFileError, match=re.escape(str(tmp_path / "meta/info.json")) + ": missing"):
        read_lerobot(tmp_path)
    with pytest.raises(DemoFileError, match="no such LeRobot dataset directory"):
        read_lerobot(tmp_path / "nowhere")


@pytest.mark.parametrize("version", ["v2.0", "v1.6", None])
def test_unsupported_codebase_version(tmp_path, version):
    write_foreign_v30(tmp_path)
    info_file = tmp_path / "meta/info.json"
    info = json.loads(info_file.read_text())
    info["codebase_version"] = version
    info_file.write_text(json.dumps(info))
    with pytest.raises(DemoFileError, match=re.escape(f"{info_file}: codebase_version {version!r} is not supported")):
        read_lerobot(tmp_path)


@pytest.mark.parametrize("version", VERSIONS)
def test_missing_data_file(tmp_path, version):
    root = write_lerobot(make_demos(), tmp_path / "ds", codebase_version=version)
    victim = root / (
        "data/chunk-000/episode_000002.parquet" if version == "v2.1" else "data/chunk-000/file-000.parquet"
    )
    victim.unlink()
    with pytest.raises(DemoFileError, match=re.escape(f"{victim}: missing (data of")):
        read_lerobot(root)


@pytest.mark.parametrize("version", VERSIONS)
def test_truncated_data_file(tmp_path, version):
    root = write_lerobot(make_demos(), tmp_path / "ds", codebase_version=version)
    victim = sorted(root.glob("data/*/*.parquet"))[-1]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    with pytest.raises(DemoFileError, match=re.escape(f"{victim}: unreadable parquet file")):
        read_lerobot(root)


def test_truncated_episode_metadata_v30(tmp_path):
    write_foreign_v30(tmp_path)
    victim = tmp_path / "meta/episodes/chunk-000/file-001.parquet"
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(DemoFileError, match=re.escape(f"{victim}: unreadable parquet file")):
        read_lerobot(tmp_path)


def test_missing_episode_metadata(tmp_path):
    write_foreign_v21(tmp_path / "a")
    (tmp_path / "a/meta/episodes.jsonl").unlink()
    with pytest.raises(DemoFileError, match=re.escape(str(tmp_path / "a/meta/episodes.jsonl")) + ": missing"):
        read_lerobot(tmp_path / "a")
    write_foreign_v30(tmp_path / "b")
    for file in (tmp_path / "b/meta/episodes/chunk-000").iterdir():
        file.unlink()
    with pytest.raises(DemoFileError, match=re.escape(str(tmp_path / "b/meta/episodes")) + ": no episode metadata"):
        read_lerobot(tmp_path / "b")


def test_a_data_file_that_lost_rows(tmp_path):
    write_foreign_v21(tmp_path)
    victim = tmp_path / "data/chunk-000/episode_000000.parquet"
    pq.write_table(pq.read_table(victim).slice(0, 3), victim)  # a valid file, one frame short
    with pytest.raises(DemoFileError, match=re.escape(f"{victim}: episode 0 has 3 rows") + ".*length is 4"):
        read_lerobot(tmp_path)


def test_a_data_column_missing(tmp_path):
    write_foreign_v30(tmp_path)
    victim = tmp_path / "data/chunk-000/file-001.parquet"
    pq.write_table(pq.read_table(victim).drop_columns(["next.reward"]), victim)
    with pytest.raises(DemoFileError, match=re.escape(f"{victim}: no column 'next.reward'")):
        read_lerobot(tmp_path)


@pytest.mark.parametrize(("key", "change"), [("total_frames", 1), ("total_episodes", -1)])
def test_counts_disagree_with_info_json(tmp_path, key, change):
    write_foreign_v30(tmp_path)
    info_file = tmp_path / "meta/info.json"
    info = json.loads(info_file.read_text())
    info[key] += change
    info_file.write_text(json.dumps(info))
    with pytest.raises(DemoFileError, match=re.escape(f"{info_file}: {key} is {info[key]} but")):
        read_lerobot(tmp_path)


def test_requested_key_missing_lists_the_available_ones(tmp_path):
    write_foreign_v21(tmp_path)
    info_file = re.escape(str(tmp_path / "meta/info.json"))
    available = re.escape(
        "['action', 'next.done', 'next.reward', 'next.success', 'observation.environment_state', 'observation.state']"
    )
    with pytest.raises(DemoFileError, match=f"{info_file}: no feature 'observation.velocity' .*{available}"):
        read_lerobot(tmp_path, observation_keys=("observation.state", "observation.velocity"))
    with pytest.raises(DemoFileError, match="no feature 'actions' \\(action\\)"):
        read_lerobot(tmp_path, action_key="actions")
    with pytest.raises(DemoFileError, match="no feature 'next.rewards' \\(reward_key\\)"):
        read_lerobot(tmp_path, reward_key="next.rewards")  # only the default may be absent


@pytest.mark.parametrize(("key", "kind"), [("observation.images.top", "video"), ("observation.images.wrist", "image")])
def test_image_and_video_keys_are_refused(tmp_path, key, kind):
    write_foreign_v21(tmp_path)
    with pytest.raises(DemoFileError, match=f"'{key}' \\(observation\\) is a {kind} feature; only low-dimensional"):
        read_lerobot(tmp_path, observation_keys=(key,))


# --- writer arguments ----------------------------------------------------------------------------


def test_writer_rejects_bad_arguments(tmp_path):
    demos = make_demos()
    with pytest.raises(ValueError, match="codebase_version 'v2.0' is not supported"):
        write_lerobot(demos, tmp_path / "a", codebase_version="v2.0")
    with pytest.raises(ValueError, match="fps must be a positive int"):
        write_lerobot(demos, tmp_path / "a", fps=0)
    with pytest.raises(ValueError, match="observation_key_name 'index'"):
        write_lerobot(demos, tmp_path / "a", observation_key_name="index")
    with pytest.raises(ValueError, match="demos lack"):
        write_lerobot(demos.exclude("action"), tmp_path / "a")
    assert not (tmp_path / "a").exists()


def test_writer_overwrites_only_lerobot_datasets(tmp_path):
    demos = make_demos()
    empty = tmp_path / "empty"
    empty.mkdir()
    write_lerobot(demos, empty)  # an empty folder is filled
    with pytest.raises(FileExistsError, match="already exists; pass overwrite=True"):
        write_lerobot(demos, empty)
    write_lerobot(demos[:5], empty, overwrite=True, codebase_version="v3.0")
    assert read_lerobot(empty).shape == (5,) and not (empty / "meta/episodes.jsonl").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="is not a LeRobot dataset"):
        write_lerobot(demos, other, overwrite=True)
    assert (other / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "other"]  # no staging folders left


def test_custom_observation_key_name(tmp_path):
    demos = make_demos(success=False)
    root = write_lerobot(demos, tmp_path / "ds", observation_key_name="observation.environment_state")
    back = read_lerobot(root, observation_keys=("observation.environment_state",))
    for key in KEYS[:-3]:
        if key != ("next", "success"):
            assert_bit_equal(back.get(key), demos.get(key), key)
    with pytest.raises(DemoFileError, match="no feature 'observation.state'"):
        read_lerobot(root)
