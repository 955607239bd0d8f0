"""``read_demos`` finds the format of what it is given and reads it back; a folder in no known format is named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from postbc.data import DemoFileError, save_demos
from postbc.data.formats import (
    detect_format,
    episodes_to_demos,
    read_demos,
    write_lerobot,
    write_minari,
    write_robomimic,
)


def demos_with_consistent_next_observations():
    """Three episodes whose next observation is the following row's observation (Minari stores T + 1 of them)."""
    rng = np.random.default_rng(0)
    episodes = []
    for steps in (3, 5, 2):
        obs = rng.normal(size=(steps + 1, 4)).astype(np.float32)
        done = np.zeros(steps, dtype=bool)
        done[-1] = True
        episodes.append({"observation": obs[:-1], "next_observation": obs[1:], "terminated": done,
                         "action": rng.uniform(-1, 1, size=(steps, 2)).astype(np.float32),
                         "reward": rng.normal(size=steps).astype(np.float32), "success": done})  # fmt: skip
    return episodes_to_demos(episodes)


def test_read_demos_detects_every_format_and_reads_it_back(tmp_path: Path):
    demos = demos_with_consistent_next_observations()
    written = {
        "robomimic": write_robomimic(demos, tmp_path / "demos.hdf5"),
        "lerobot": write_lerobot(demos, tmp_path / "lerobot"),
        "minari": write_minari(demos, "tests/formats-v0", root=tmp_path / "minari"),
        "postbc": save_demos(demos, tmp_path / "postbc"),
    }
    assert written["minari"] == tmp_path / "minari" / "tests" / "formats-v0"
    for name, path in written.items():
        assert detect_format(path) == name
        back = read_demos(path)
        for key in demos.keys(True, True):
            assert torch.equal(back.get(key), demos.get(key)), (name, key)


def test_unknown_sources_are_named(tmp_path: Path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DemoFileError, match=r"notes.txt: a file, but not .hdf5 / .h5"):
        read_demos(tmp_path / "notes.txt")
    with pytest.raises(DemoFileError, match=r"not a demo folder postbc knows .* contents: \['notes.txt'\]"):
        read_demos(tmp_path)
    with pytest.raises(ValueError, match=r"format must be 'auto' or one of"):
        read_demos(tmp_path, format="d4rl")
