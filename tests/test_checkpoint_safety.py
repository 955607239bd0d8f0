"""Checkpoints load without running code, keep what resuming needs, and store a replay buffer's filled rows only."""

from __future__ import annotations

import ast
import io
import os
import random
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from postbc.train.checkpoint import UnsafeCheckpointError, load_checkpoint, rng_state, save_checkpoint, set_rng_state

ROOT = Path(__file__).resolve().parents[1]


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name:
            return kw.value.value if isinstance(kw.value, ast.Constant) else "<not a constant>"
    return None


def unsafe_loads(root: Path = ROOT) -> list[str]:
    """Every call in postbc/, recipes/, benchmarks/, studies/, tools/ and tests/ (this file, which names what it
    looks for, aside) that could unpickle a file: ``file:line: what``."""
    found = []
    for folder in ("postbc", "recipes", "benchmarks", "studies", "tools", "tests"):
        for file in sorted((root / folder).rglob("*.py")):
            if file == Path(__file__).resolve():
                continue
            text = file.read_text()
            where = file.relative_to(root)
            for node in ast.walk(ast.parse(text)):
                if not isinstance(node, ast.Call):
                    continue
                func = node.func
                name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
                owner = getattr(func.value, "id", None) if isinstance(func, ast.Attribute) else None
                if name == "load" and owner == "torch" and _keyword(node, "weights_only") is not True:
                    found.append(f"{where}:{node.lineno}: torch.load without weights_only=True")
                if name in ("load", "loads") and owner == "pickle":
                    found.append(f"{where}:{node.lineno}: pickle.{name}")
                if _keyword(node, "allow_pickle") is True:
                    found.append(f"{where}:{node.lineno}: allow_pickle=True")
                if name == "load_memmap" and _keyword(node, "allow_pickle") is not False:
                    found.append(f"{where}:{node.lineno}: load_memmap without allow_pickle=False")
            found += [f"{where}:{i}: weights_only=False" for i, line in enumerate(text.splitlines(), 1)
                      if "weights_only=False" in line]  # fmt: skip
    return found


def test_no_file_in_the_package_is_loaded_with_pickle():
    assert unsafe_loads() == []


def test_the_scan_finds_an_unsafe_load(tmp_path):
    (tmp_path / "postbc").mkdir()
    (tmp_path / "recipes").mkdir()
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "studies").mkdir()
    (tmp_path / "tools").mkdir()
    code = "import torch\nx = torch.load('f.pt')\ny = torch.load('g.pt', weights_only=True)\n"
    (tmp_path / "postbc" / "m.py").write_text(code)
    assert unsafe_loads(tmp_path) == ["postbc/m.py:2: torch.load without weights_only=True"]


class Payload:
    """Unpickling this runs ``os.system``: it writes the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"echo ran > '{self.marker}'",)


def planted_payload(tmp: Path) -> Path:
    path = tmp / "evil.pt"
    torch.save({"step": 3, "w": Payload(tmp / "marker")}, path)
    return path


def test_a_planted_payload_is_refused_and_never_runs(tmp_path):
    path = planted_payload(tmp_path)
    with pytest.raises(UnsafeCheckpointError, match=r"evil\.pt: .*'posix\.system'.*nothing in it was run"):
        load_checkpoint(path)
    assert not (tmp_path / "marker").exists()


def test_a_file_of_pickled_tensordicts_is_refused_naming_the_classes(tmp_path):
    path = tmp_path / "old.pt"
    torch.save({"pending": TensorDict(a=torch.ones(2), batch_size=[2]), "numpy": np.random.get_state()}, path)
    with pytest.raises(UnsafeCheckpointError, match=r"old\.pt: .*tensordict\._td\.TensorDict"):
        load_checkpoint(path)


def test_what_a_resume_needs_comes_back_with_its_types(tmp_path):
    nested = TensorDict(b=torch.arange(6.0).reshape(2, 3), batch_size=[2, 3])
    batch = TensorDict({"a": torch.ones(2, 1), "next": nested}, batch_size=[2])
    batch.set_non_tensor("task", "push")
    module = torch.nn.BatchNorm1d(3)
    state = {"pending": batch, "kept": [batch[:1]], "model": module.state_dict(), "rng": rng_state(),
             "np_scalar": np.float64(0.25), "array": np.arange(4, dtype=np.uint32),
             "od": OrderedDict(x=(1, None))}  # fmt: skip
    save_checkpoint(state, tmp_path / "c.pt")
    torch.load(tmp_path / "c.pt", weights_only=True)  # the file itself holds no pickled class
    out = load_checkpoint(tmp_path / "c.pt")
    assert type(out["pending"]) is TensorDict and out["pending"].batch_size == torch.Size([2])
    assert out["pending"]["next"].batch_size == torch.Size([2, 3]) and out["pending"]["task"] == "push"
    assert (out["pending"] == batch).all() and (out["kept"][0] == batch[:1]).all()
    assert out["model"]._metadata == module.state_dict()._metadata  # module versions, for load_state_dict
    assert type(out["np_scalar"]) is np.float64 and out["array"].dtype == np.uint32
    assert out["od"] == OrderedDict(x=(1, None)) and type(out["od"]) is OrderedDict
    set_rng_state(out["rng"])
    draws = (torch.rand(3), np.random.rand(3), random.random())
    set_rng_state(state["rng"])
    assert torch.equal(draws[0], torch.rand(3)) and np.array_equal(draws[1], np.random.rand(3))
    assert draws[2] == random.random()


def test_an_object_a_checkpoint_cannot_hold_is_named_and_nothing_is_written(tmp_path):
    with pytest.raises(TypeError, match=r"state\['finetuner'\]\['schedule'\] is a builtins.function"):
        save_checkpoint({"finetuner": {"schedule": lambda t: t}}, tmp_path / "c.pt")
    with pytest.raises(ValueError, match=r"state\['x'\] has a '__postbc__' key"):
        save_checkpoint({"x": {"__postbc__": 1}}, tmp_path / "c.pt")
    assert list(tmp_path.iterdir()) == []


def buffer(capacity: int, rows: int) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=RandomSampler(), batch_size=8)
    if rows:
        g = torch.Generator().manual_seed(0)
        rb.extend(TensorDict({"observation": torch.randn(rows, 3, generator=g), ("next", "reward"): torch.rand(rows, 1,
                              generator=g)}, batch_size=[rows]))  # fmt: skip
    return rb


def test_a_replay_buffer_keeps_its_filled_rows_only_and_resumes_exactly(tmp_path):
    rb = buffer(100_000, 40)
    full = io.BytesIO()
    torch.save(rb.state_dict(), full)
    save_checkpoint({"buffer": rb.state_dict()}, tmp_path / "c.pt")
    assert os.path.getsize(tmp_path / "c.pt") < 20_000 < full.tell() // 100  # 40 rows, not 100k
    back = buffer(100_000, 0)
    back.load_state_dict(load_checkpoint(tmp_path / "c.pt")["buffer"])
    assert len(back) == 40 and back.storage._storage.batch_size == torch.Size([100_000])
    more = TensorDict({"observation": torch.ones(5, 3), ("next", "reward"): torch.ones(5, 1)}, batch_size=[5])
    for b in (rb, back):
        b.extend(more)
    torch.manual_seed(1)
    a = rb.sample()
    torch.manual_seed(1)
    assert (back.sample() == a).all() and (back[:45] == rb[:45]).all()


def test_a_full_storage_is_stored_whole(tmp_path):
    rb = buffer(16, 20)  # wrapped around: every row is filled
    save_checkpoint({"buffer": rb.state_dict()}, tmp_path / "c.pt")
    back = buffer(16, 0)
    back.load_state_dict(load_checkpoint(tmp_path / "c.pt")["buffer"])
    assert len(back) == 16 and (back[:] == rb[:]).all()
