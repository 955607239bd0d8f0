"""collect_demos layout, save/load round trip, and clear errors on damaged or foreign files."""

import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv

from postbc.data.demos import DemoFileError, collect_demos, load_demos, read_header, save_demos
from tests.toy_envs import CoinEnv, CountingEnv


def constant_policy(value):
    return TensorDictModule(
        lambda obs: torch.full((1,), value) + 0 * obs, in_keys=["observation"], out_keys=["action"]
    )


def coin_policy(seed):
    gen = torch.Generator().manual_seed(seed)
    return TensorDictModule(
        lambda obs: torch.randn(1, generator=gen), in_keys=["observation"], out_keys=["action"]
    )


def test_collect_layout():
    env = TransformedEnv(CountingEnv(terminate_at=4), StepCounter())
    demos = collect_demos(env, constant_policy(1.0), 3, progress=False)
    assert demos.shape == (12,)
    assert demos["episode"].tolist() == [0] * 4 + [1] * 4 + [2] * 4
    assert demos["step_count"].flatten().tolist() == [0, 1, 2, 3] * 3
    assert demos["next", "done"].flatten().tolist() == [False, False, False, True] * 3
    torch.testing.assert_close(demos["next", "observation"][:4].flatten(), torch.tensor([1.0, 2.0, 3.0, 4.0]))


def test_only_success_keeps_successful_episodes():
    env = TransformedEnv(CoinEnv(length=3), StepCounter())
    demos = collect_demos(env, coin_policy(0), 10, only_success=True, progress=False)
    assert demos["episode"].unique().numel() == 10
    for e in range(10):
        assert demos["next", "success"][demos["episode"] == e].any()


def test_only_success_gives_up_with_a_clear_error():
    env = TransformedEnv(CountingEnv(terminate_at=2), StepCounter())
    with pytest.raises(RuntimeError, match="successful episodes"):
        collect_demos(env, constant_policy(1.0), 2, only_success=True, max_attempts=3, progress=False)


def make_demos(seed: int):
    """Random demos of 3 episodes; ``seed`` changes their values and their length."""
    g = torch.Generator().manual_seed(seed)
    n = 12 + 3 * seed
    return TensorDict(observation=torch.randn(n, 3, generator=g), action=torch.randn(n, 2, generator=g),
                      episode=torch.arange(n) * 3 // n, batch_size=[n])  # fmt: skip


@pytest.fixture
def saved(tmp_path):
    env = TransformedEnv(CountingEnv(terminate_at=5, success_at=3), StepCounter())
    demos = collect_demos(env, constant_policy(0.5), 4, progress=False)
    path = save_demos(demos, tmp_path / "demos", metadata={"env": "counting", "noise_std": 0.1})
    return demos, path


def test_round_trip_is_exact(saved):
    demos, path = saved
    loaded = load_demos(path)
    assert set(loaded.keys(True, True)) == set(demos.keys(True, True))
    for key in demos.keys(True, True):
        assert torch.equal(loaded[key], demos[key]), key
        assert loaded[key].dtype == demos[key].dtype
    header = read_header(path)
    assert header["num_episodes"] == 4 and header["num_transitions"] == 20
    assert header["num_successful_episodes"] == 4
    assert header["metadata"] == {"env": "counting", "noise_std": 0.1}


def test_save_refuses_to_overwrite_unless_asked(saved):
    demos, path = saved
    with pytest.raises(FileExistsError):
        save_demos(demos, path)
    save_demos(demos[:10], path, overwrite=True)
    assert load_demos(path).shape == (10,)


def test_missing_directory(tmp_path):
    with pytest.raises(DemoFileError, match="no such demo directory"):
        load_demos(tmp_path / "nope")


def test_truncated_file_is_named(saved):
    _, path = saved
    file = path / "data" / "next" / "observation.memmap"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoFileError, match=r"next/observation\.memmap.*truncated"):
        load_demos(path)


def test_missing_file_is_named(saved):
    _, path = saved
    (path / "data" / "action.memmap").unlink()
    with pytest.raises(DemoFileError, match=r"action\.memmap: missing"):
        load_demos(path)


def test_foreign_directory(tmp_path):
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "header.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(DemoFileError, match="expected 'postbc-demos'"):
        load_demos(tmp_path / "other")
    (tmp_path / "other" / "header.json").write_text("{not json")
    with pytest.raises(DemoFileError, match="not valid JSON"):
        load_demos(tmp_path / "other")


def test_header_data_mismatch(saved):
    _, path = saved
    header = json.loads((path / "header.json").read_text())
    header["keys"]["action"]["shape"] = [20, 3]
    (path / "header.json").write_text(json.dumps(header))
    with pytest.raises(DemoFileError, match="action"):
        load_demos(path)


def test_newer_version_is_refused(saved):
    _, path = saved
    header = json.loads((path / "header.json").read_text())
    header["version"] = 99
    (path / "header.json").write_text(json.dumps(header))
    with pytest.raises(DemoFileError, match="version 99"):
        load_demos(path)


def test_concurrent_writers_and_a_reader_never_see_half_a_demo_set(tmp_path):
    """Two writers replace the same set 25 times each while a reader loads it 100 times: every load
    is one of the two sets exactly, no writer crashes, and no aside or staging directory is left."""
    import threading

    sets = [make_demos(seed) for seed in (1, 2)]
    path = tmp_path / "demos"
    save_demos(sets[0], path)
    errors: list[BaseException] = []

    def writer(which):
        try:
            for _ in range(25):
                save_demos(sets[which], path, overwrite=True)
        except BaseException as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=writer, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    loads = 0
    for _ in range(100):
        loaded = load_demos(path, retries=50).clone()
        assert any(loaded.shape == d.shape and bool((loaded == d).all()) for d in sets)
        loads += 1
    for t in threads:
        t.join()
    assert not errors, errors
    assert loads == 100 and sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


def test_save_refuses_to_replace_what_is_not_a_demo_set_and_non_finite_demos(tmp_path):
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a postbc demo set"):
        save_demos(make_demos(0), precious, overwrite=True)
    assert (precious / "notes.txt").read_text() == "mine"
    bad = make_demos(0)
    bad["observation"][3, 1] = float("nan")
    with pytest.raises(ValueError, match="'observation' holds non-finite values \\(first at row 3\\)"):
        save_demos(bad, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_load_detects_a_same_size_corruption_by_checksum(tmp_path):
    path = save_demos(make_demos(0), tmp_path / "demos")
    file = path / "data" / "action.memmap"
    raw = bytearray(file.read_bytes())
    raw[5] ^= 0x01  # one flipped bit, same size
    file.write_bytes(bytes(raw))
    with pytest.raises(DemoFileError, match="action.memmap: checksum mismatch for key 'action'"):
        load_demos(path, retries=0)
