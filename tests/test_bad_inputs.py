"""Bad inputs give clear errors that name the key, file, step or setting at fault, and lose nothing.

One table: each case builds a bad input the way a user would and states the exception type and a
pattern its message must contain (the thing at fault). ``CASES`` is the table the reliability notes
are generated from (``python -m tests.test_bad_inputs``).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from postbc.data import Normalizer, demo_buffer, load_demos, save_demos
from postbc.data.demos import DemoFileError, DestinationExistsError, collect_demos
from postbc.data.formats import episodes_to_demos, write_lerobot, write_minari, write_robomimic
from postbc.envs.experts import make_expert
from postbc.evaluate import evaluate
from postbc.posterior import PosteriorEnsemble
from postbc.train import pretrain
from postbc.train.checkpoint import UnsafeCheckpointError, load_checkpoint, save_checkpoint
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise
from tests.test_checkpoint_safety import planted_payload


def demos(n: int = 12, *, nan_at: tuple[str, int] | None = None) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    td = TensorDict(observation=torch.randn(n, 3, generator=g), action=torch.rand(n, 2, generator=g) * 2 - 1,
                    episode=torch.arange(n) * 3 // max(n, 1), batch_size=[n])  # fmt: skip
    if nan_at is not None:
        key, row = nan_at
        td[key][row, 0] = float("nan")
    return td


def saved(tmp: Path) -> Path:
    return save_demos(demos(), tmp / "demos")


def edit_header(tmp: Path, edit: Callable[[dict], None]) -> Path:
    path = saved(tmp)
    header = json.loads((path / "header.json").read_text())
    edit(header)
    (path / "header.json").write_text(json.dumps(header))
    return path


def garble_header(tmp: Path) -> Path:
    path = saved(tmp)
    (path / "header.json").write_bytes(b"\xff\xfe\x00")
    return path


def user_directory(tmp: Path) -> Path:
    mine = tmp / "mine"
    mine.mkdir()
    (mine / "f.txt").write_text("x")
    return mine


def flip_a_bit(tmp: Path) -> Path:
    path = saved(tmp)
    file = path / "data" / "observation.memmap"
    raw = bytearray(file.read_bytes())
    raw[7] ^= 0x10
    file.write_bytes(bytes(raw))
    return path


def truncated_checkpoint(tmp: Path) -> Path:
    path = tmp / "ckpt.pt"
    save_checkpoint({"w": torch.ones(1000)}, path)
    path.write_bytes(path.read_bytes()[:100])
    return path


def pad_key_missing():
    from postbc.losses import DiffusionLoss
    from postbc.modules import DiffusionPolicy

    loss = DiffusionLoss(DiffusionPolicy(3, 2, horizon=2, width=16, num_blocks=1))
    loss.set_keys(action_is_pad="nope")
    batch = TensorDict(observation=torch.randn(4, 3), action=torch.rand(4, 2, 2), batch_size=[4])
    return loss(batch)


class NaNLoss(nn.Module):
    """A loss whose output turns NaN at its third call (a diverging run)."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(1))
        self.calls = 0

    def forward(self, batch):
        self.calls += 1
        scale = float("nan") if self.calls >= 3 else 1.0
        return {"loss_fit": (self.w * scale - batch["action"].mean()).square().sum()}


def nan_policy():
    from tensordict.nn import TensorDictModule

    return TensorDictModule(lambda obs: obs[..., :1] * float("nan"), in_keys=["observation"], out_keys=["action"])


def counting_env():
    from torchrl.envs import StepCounter, TransformedEnv

    from tests.toy_envs import CountingEnv

    return TransformedEnv(CountingEnv(terminate_at=4), StepCounter())


def negative_covariance():
    from postbc.transforms.posterior_noise import PosteriorNoise

    cov = -torch.eye(2).expand(4, 2, 2)  # (B, D, D): -I, not a covariance
    return PosteriorNoise(1.0)(TensorDict(action=torch.zeros(4, 1, 2), action_cov=cov, batch_size=[4]))


def foreign_finetuning_checkpoint(tmp: Path):
    from tests.test_driver import Recording, _run

    path = tmp / "dsrl_old.pt"
    save_checkpoint({"counters": {"env_steps": 3}}, path)  # a loop's checkpoint from before the shared driver
    return _run(Recording(), total_steps=12, checkpoint=path)


def pickled_tensordict_checkpoint(tmp: Path) -> Path:
    path = tmp / "old.pt"
    torch.save({"pending": TensorDict(a=torch.ones(2), batch_size=[2])}, path)  # pickled, as before the fix
    return path


def file_hashes(folder: Path) -> dict[str, str]:
    return {str(f.relative_to(folder)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(folder.rglob("*")) if f.is_file()}  # fmt: skip


def write_into_loaded_demos(tmp: Path) -> None:
    path = saved(tmp)
    before = file_hashes(path)
    loaded = load_demos(path, retries=0)
    loaded["action"].clamp_(0, 0.5)
    assert float(loaded["action"].min()) >= 0.0  # the write is seen in memory
    assert file_hashes(path) == before, "the demo files changed"
    assert (load_demos(path, retries=0) == demos()).all()


def format_demos() -> TensorDict:
    steps = np.arange(4, dtype="float32")[:, None].repeat(2, 1)  # observations 0, 1, 2, 3
    ep = {"observation": steps[:3], "next_observation": steps[1:], "action": np.zeros((3, 1), "float32")}
    return episodes_to_demos([ep, ep])


def user_file(tmp: Path, name: str = "notes.txt") -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / name).write_text("my notes")
    return tmp / name


def foreign_hdf5(tmp: Path) -> Path:
    import h5py

    with h5py.File(tmp / "other.h5", "w") as f:
        f.create_dataset("weights", data=[1.0, 2.0])
    return tmp / "other.h5"


def foreign_info_json(tmp: Path) -> Path:
    mine = user_directory(tmp)
    (mine / "meta").mkdir()
    (mine / "meta" / "info.json").write_text(json.dumps({"tool": "not LeRobot"}))
    return mine


WRITERS = {  # each writer, aimed at ``destination`` (robomimic: a file; the others: a folder)
    "save_demos": lambda d, **kw: save_demos(demos(), d, **kw),
    "write_robomimic": lambda d, **kw: write_robomimic(format_demos(), d, **kw),
    "write_lerobot": lambda d, **kw: write_lerobot(format_demos(), d, **kw),
    "write_minari": lambda d, **kw: write_minari(format_demos(), d.name, root=d.parent, **kw),
}


def nan_at_step_2_of_episode_1():
    from tensordict.nn import TensorDictModule

    calls = []

    def act(obs):  # call 1 is evaluate's shape probe, calls 2-5 episode 0 (4 steps), call 8 step 2 of episode 1
        calls.append(1)
        return obs[..., :1] * (float("nan") if len(calls) == 8 else 0.0)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])


class DiskFull:
    """A file whose writes fail with ENOSPC after ``room`` bytes (a full disk, where no tmpfs can be mounted)."""

    def __init__(self, file, room: int = 0):
        self.file, self.room = file, room

    def write(self, data) -> int:
        size = len(data.encode()) if isinstance(data, str) else memoryview(data).nbytes
        if size > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= size
        return self.file.write(data)

    def __getattr__(self, name):
        return getattr(self.file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()


def on_a_full_disk(module, name: str, room: int = 0):
    """Patch ``module.name`` (``open`` or ``os.fdopen``) to hand out files of a disk with ``room`` bytes left."""
    real = getattr(module, name, None) or open

    def full(*args, **kwargs):
        return DiskFull(real(*args, **kwargs), room)

    return mock.patch.object(module, name, full, create=True)


def save_demos_on_a_full_disk(tmp: Path) -> None:
    import postbc.data.demos as demos_module

    with on_a_full_disk(demos_module, "open"):
        try:
            save_demos(demos(), tmp / "d")
        finally:
            assert sorted(p.name for p in tmp.iterdir()) == [], "the staging folder was left behind"


def checkpoint_on_a_full_disk(tmp: Path) -> None:
    save_checkpoint({"w": torch.ones(3)}, tmp / "ckpt.pt")
    with on_a_full_disk(os, "fdopen", room=200):  # torch's zip writer gets a few records in, then ENOSPC
        try:
            save_checkpoint({"w": torch.ones(10_000)}, tmp / "ckpt.pt")
        finally:
            assert sorted(p.name for p in tmp.iterdir()) == ["ckpt.pt"], "a temporary file was left behind"
            assert torch.equal(load_checkpoint(tmp / "ckpt.pt")["w"], torch.ones(3)), "the previous checkpoint changed"


HDF5_DISK_FULL = ("Unable to synchronously create dataset (file write failed: time = Fri Dec 25 02:20:10 2026\n, "
                  "filename = 'main_data.hdf5', file descriptor = 3, errno = 28, error message = 'No space left on "
                  "device', buf = 0x555d9c6365b0, total write size = 1672, bytes this sub-write = 1672, "
                  "offset = 65536)")
# h5py's own words on a real 1 MiB disk (test_the_dataset_writers_on_a_real_full_disk_name_enospc runs it there)


def minari_on_a_full_disk(tmp: Path) -> None:
    import minari

    def full(dataset_id, *args, **kwargs):
        raise ValueError(HDF5_DISK_FULL)

    with mock.patch.object(minari, "create_dataset_from_buffers", full):
        try:
            write_minari(format_demos(), "mine-v0", root=tmp)
        finally:
            assert sorted(p.name for p in tmp.iterdir()) == [], "the staging folder was left behind"


def lerobot_on_a_full_disk(tmp: Path) -> None:
    import pyarrow.parquet as pq

    def full(*args, **kwargs):  # pyarrow's own words on a real full disk
        raise OSError(errno.ENOSPC, "Error writing bytes to file. Detail: [errno 28] No space left on device")

    with mock.patch.object(pq, "write_table", full):
        try:
            write_lerobot(format_demos(), tmp / "lerobot")
        finally:
            assert sorted(p.name for p in tmp.iterdir()) == [], "the staging folder was left behind"


def run_file_on_a_full_disk(tmp: Path) -> None:
    from postbc.files import atomic_write_json

    with on_a_full_disk(os, "fdopen"):
        atomic_write_json(tmp / "run" / "result.json", {"success": 0.5})


def robomimic_mask_listing_a_demo_twice(tmp: Path):
    import h5py

    from postbc.data.formats import read_robomimic

    path = write_robomimic(format_demos(), tmp / "d.hdf5", filter_keys={"train": [0]})
    with h5py.File(path, "a") as f:
        del f["mask/train"]
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_1", b"demo_0"]))
    return read_robomimic(path, filter_key="train")


def minari_with_a_wrong_total_steps(tmp: Path):
    from postbc.data.formats import read_minari

    write_minari(format_demos(), "x-v0", root=tmp)
    metadata = tmp / "x-v0" / "data" / "metadata.json"
    edited = json.loads(metadata.read_text())
    assert edited["total_steps"] == 6
    metadata.write_text(json.dumps({**edited, "total_steps": 99}))
    return read_minari("x-v0", root=tmp)


def flip_a_bit_after_dropping_the_checksums(tmp: Path, *, write_id: bool = True) -> Path:
    path = flip_a_bit(tmp)
    header = json.loads((path / "header.json").read_text())
    del header["checksums"]
    if not write_id:  # a set of a postbc before checksums (and write ids) were recorded
        del header["write_id"]
    (path / "header.json").write_text(json.dumps(header))
    return path


def an_older_set_without_checksums_loads_with_a_warning(tmp: Path) -> None:
    path = flip_a_bit_after_dropping_the_checksums(tmp, write_id=False)
    with pytest.warns(UserWarning, match=r"header\.json: records no checksums .*corrupted data file cannot be"):
        assert load_demos(path, retries=0).shape == (12,)


def lerobot_data_path_outside_the_dataset(tmp: Path):
    import shutil

    from postbc.data.formats import read_lerobot

    root = write_lerobot(format_demos(), tmp / "ds")
    shutil.copytree(root / "data", tmp / "outside" / "data")  # a readable file there: only the check refuses it
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "data_path": "../outside/" + info["data_path"]}))
    return read_lerobot(root)


def a_245_character_name(tmp: Path) -> None:
    from postbc.files import atomic_write_text

    name = "a" * 245
    atomic_write_text(tmp / f"{name}.json", "{}")
    save_checkpoint({"w": torch.ones(2)}, tmp / f"{name}.pt")
    save_demos(demos(), tmp / name)
    assert sorted(p.name for p in tmp.iterdir()) == sorted([name, f"{name}.json", f"{name}.pt"])


def rewrites_keep_the_mode(tmp: Path) -> None:
    from postbc.files import atomic_write_text

    old = os.umask(0o027)
    try:
        (tmp / "shared.json").write_text("{}")
        os.chmod(tmp / "shared.json", 0o644)
        atomic_write_text(tmp / "shared.json", "[1]")
        atomic_write_text(tmp / "new.json", "[1]")
        save_demos(demos(), tmp / "demos")
        os.chmod(tmp / "demos", 0o755)
        save_demos(demos(), tmp / "demos", overwrite=True)
        save_demos(demos(), tmp / "new_demos")
    finally:
        os.umask(old)
    modes = {p.name: oct(p.stat().st_mode & 0o777) for p in tmp.iterdir()}
    assert modes == {"shared.json": "0o644", "new.json": "0o640", "demos": "0o755", "new_demos": "0o750"}, modes


def write_through_a_symlink(tmp: Path) -> None:
    from postbc.files import atomic_write_text

    (tmp / "real").mkdir()
    (tmp / "real" / "result.json").write_text("{}")
    (tmp / "result.json").symlink_to(tmp / "real" / "result.json")
    atomic_write_text(tmp / "result.json", "[1]")
    save_checkpoint({"w": torch.ones(2)}, tmp / "real" / "ckpt.pt")
    (tmp / "ckpt.pt").symlink_to(tmp / "real" / "ckpt.pt")
    save_checkpoint({"w": torch.zeros(2)}, tmp / "ckpt.pt")
    assert (tmp / "result.json").is_symlink() and (tmp / "real" / "result.json").read_text() == "[1]"
    assert (tmp / "ckpt.pt").is_symlink()
    assert torch.equal(load_checkpoint(tmp / "real" / "ckpt.pt")["w"], torch.zeros(2))


def demos_through_a_symlink(tmp: Path):
    real = save_demos(demos(), tmp / "real")
    (tmp / "link").symlink_to(real)
    try:
        save_demos(demos(), tmp / "link", overwrite=True)
    finally:
        assert (tmp / "link").is_symlink() and load_demos(real, retries=0).shape == (12,)


def a_truncated_cached_policy_is_rebuilt(tmp: Path) -> None:
    from postbc.files import atomic_save
    from postbc.pipeline.cache import StageCache

    cache, built = StageCache(tmp), []

    def build():
        built.append(1)
        return {"policy": torch.full((1000,), float(len(built)))}

    def get():  # the pretraining stage's save and load
        return cache.get("pretrain", {"seed": 0}, build, lambda obj, d: atomic_save(obj, d / "policy.pt"),
                         lambda d: torch.load(d / "policy.pt", weights_only=True))  # fmt: skip

    get()
    policy = cache.dir("pretrain", {"seed": 0}) / "policy.pt"
    policy.write_bytes(policy.read_bytes()[:100])  # a disk that lost the end of the file; DONE is still there
    with pytest.warns(UserWarning, match=r"pretrain/[0-9a-f]+ is marked DONE but cannot be loaded .*rebuilding it"):
        obj, hit = get()
    assert not hit and len(built) == 2 and torch.equal(obj["policy"], torch.full((1000,), 2.0))
    assert get()[1] and torch.equal(load_checkpoint(policy)["policy"], obj["policy"])


def float64_demos_are_cast(tmp: Path) -> None:
    wide = demos().apply(lambda x: x.double() if x.is_floating_point() else x)
    with pytest.warns(UserWarning, match=r"demo_buffer: 'observation', 'action' of dtype float64 cast to float32"):
        batch = demo_buffer(wide, batch_size=4, horizon=2).sample()
    assert batch["observation"].dtype == batch["action"].dtype == torch.float32


def actions_outside_the_box(tmp: Path) -> None:
    wide = demos()
    wide["action"] = wide["action"] * 5  # demos in other units than the env's [-1, 1] box
    with pytest.warns(UserWarning, match=r"Normalizer.fit: 'action' reaches max \|a\| = 4\.8.*outside the action box"):
        Normalizer.fit(wide, action_low=-torch.ones(2), action_high=torch.ones(2))


def a_failed_check_leaves_nothing(tmp: Path) -> None:
    from postbc import pipeline
    from tests.test_recipes import compose_cfg

    try:
        pipeline.run(compose_cfg([f"run_dir={tmp / 'run'}", f"cache_dir={tmp / 'cache'}", "env.gamma=1.5"]))
    finally:
        assert list(tmp.iterdir()) == [], "the failed run left files"


@dataclass(frozen=True)
class Case:
    id: str
    run: Callable[[Path], object]
    error: type[BaseException] | None  # None: the input is handled, and ``run`` checks that nothing is lost
    names: str  # a regex the message must contain: the key, file, step or setting at fault (or what holds)
    before: str  # what happened before the fix (for the reliability notes)


CASES = [
    Case("save_demos: NaN observation", lambda t: save_demos(demos(nan_at=("observation", 4)), t / "d"),
         ValueError, r"'observation' holds non-finite values \(first at row 4\)", "silently saved"),
    Case("save_demos: zero rows", lambda t: save_demos(demos(0), t / "d"), ValueError, r"no rows", "raw error"),
    Case("save_demos: overwrite a user directory", lambda t: save_demos(demos(), user_directory(t), overwrite=True),
         FileExistsError, r"mine is not a postbc demo set", "deleted the directory"),
    Case("load_demos: binary header", lambda t: load_demos(garble_header(t), retries=0), DemoFileError,
         r"header.json: not valid JSON", "raw UnicodeDecodeError"),
    Case("load_demos: header without keys", lambda t: load_demos(edit_header(t, lambda h: h.pop("keys")), retries=0),
         DemoFileError, r"header.json: no 'keys' schema", "raw KeyError"),
    Case("load_demos: header with a bad dtype",
         lambda t: load_demos(edit_header(t, lambda h: h["keys"]["action"].update(dtype="float99")), retries=0),
         DemoFileError, r"key 'action' has no valid shape/dtype", "raw AttributeError"),
    Case("load_demos: same-size bit flip", lambda t: load_demos(flip_a_bit(t), retries=0), DemoFileError,
         r"observation.memmap: checksum mismatch for key 'observation'", "loaded a NaN or a wrong value"),
    Case("collect_demos: NaN actions", lambda t: collect_demos(counting_env(), nan_policy(), 1, progress=False),
         ValueError, r"collect_demos, episode attempt 1: 'action' holds non-finite", "silently collected"),
    Case("Normalizer.fit: NaN action", lambda t: Normalizer.fit(demos(nan_at=("action", 2))), ValueError,
         r"Normalizer.fit: 'action' holds non-finite values \(first at row 2\)", "NaN centre and scale"),
    Case("Normalizer.fit: zero rows", lambda t: Normalizer.fit(demos(0)), ValueError, r"Normalizer.fit: .*no rows",
         "raw error"),
    Case("demo_buffer: NaN observation", lambda t: demo_buffer(demos(nan_at=("observation", 0)), batch_size=4),
         ValueError, r"demo_buffer: 'observation' holds non-finite", "silently sampled NaN"),
    Case("demo_buffer: batch_size 0", lambda t: demo_buffer(demos(), batch_size=0), ValueError,
         r"demo_buffer: batch_size must be >= 1", "raw error at sample time"),
    Case("PosteriorEnsemble.fit: NaN action",
         lambda t: PosteriorEnsemble(3, 2, num_members=2).fit(demos(nan_at=("action", 5)), steps=2, progress=False),
         ValueError, r"PosteriorEnsemble.fit: 'action' holds non-finite", "every parameter NaN"),
    Case("PosteriorEnsemble.fit: steps -5",
         lambda t: PosteriorEnsemble(3, 2, num_members=2).fit(demos(), steps=-5, progress=False), ValueError,
         r"steps, batch_size and lr must be > 0, got -5", "UnboundLocalError"),
    Case("pretrain: loss turns NaN",
         lambda t: pretrain(NaNLoss(), demo_buffer(demos(), batch_size=4), steps=5, progress=False),
         FloatingPointError, r"non-finite loss or gradient at step 2", "returned normally with NaN weights"),
    Case("load_checkpoint: truncated file", lambda t: load_checkpoint(truncated_checkpoint(t)), RuntimeError,
         r"ckpt.pt: not a readable checkpoint", "raw unpickling error naming no file"),
    Case("DiffusionLoss: set_keys(action_is_pad=...) to a key the data lacks", lambda t: pad_key_missing(),
         KeyError, r"the batch has no 'nope' entry", "trained silently without pad masking"),
    Case("pretrain: lr 0", lambda t: pretrain(NaNLoss(), demo_buffer(demos(), batch_size=4), steps=2, lr=0.0,
                                              progress=False),
         ValueError, r"pretrain: lr must be a finite number > 0, got 0.0", "trained nothing without a word"),
    Case("PosteriorNoise: covariance -I", lambda t: negative_covariance(), ValueError,
         r"'action_cov' is not a covariance: negative variances", "zero noise, silently"),
    Case("run_finetuning: a checkpoint of another layout", foreign_finetuning_checkpoint, ValueError,
         r"dsrl_old.pt: not a finetuning checkpoint", "new in the shared driver"),
    Case("make_expert: noise_std NaN", lambda t: make_expert("metaworld/push-v3", noise_std=float("nan"), seed=0),
         ValueError, r"noise_std must be a finite number >= 0, got nan", "added no noise"),
    Case("load_checkpoint: a pickled os.system payload", lambda t: load_checkpoint(planted_payload(t)),
         UnsafeCheckpointError, r"evil\.pt: not a readable checkpoint: it asks for the Python objects "
         r"\['posix\.system'\].*nothing in it was run", "ran the payload, then loaded"),
    Case("load_checkpoint: pickled TensorDicts (a file of an older postbc)",
         lambda t: load_checkpoint(pickled_tensordict_checkpoint(t)), UnsafeCheckpointError,
         r"old\.pt: .*'tensordict\._td\.TensorDict'", "unpickled whatever the file asked for"),
    Case("save_checkpoint: a function in the state", lambda t: save_checkpoint({"finetuner": {"f": len}}, t / "c.pt"),
         TypeError, r"state\['finetuner'\]\['f'\] is a builtins.builtin_function_or_method",
         "pickled a reference to it"),
    Case("load_demos: an in-place write on a loaded set", write_into_loaded_demos, None,
         "the files keep their bytes (copy-on-write mapping); the set loads again as saved", "rewrote the files"),
    Case("write_robomimic: overwrite a user's text file",
         lambda t: write_robomimic(format_demos(), user_file(t), overwrite=True), DestinationExistsError,
         r"notes\.txt is not a robomimic HDF5 file \(not an HDF5 file\); refusing", "deleted the file"),
    Case("write_robomimic: overwrite an HDF5 file of another kind",
         lambda t: write_robomimic(format_demos(), foreign_hdf5(t), overwrite=True), DestinationExistsError,
         r"other\.h5 is not a robomimic HDF5 file \(an HDF5 file without a 'data' group\)", "deleted the file"),
    Case("write_robomimic: a folder in the way", lambda t: write_robomimic(format_demos(), t, overwrite=True),
         DestinationExistsError, r"is not a robomimic HDF5 file \(a folder\)", "raw IsADirectoryError"),
    Case("save_demos: overwrite a user's file", lambda t: save_demos(demos(), user_file(t), overwrite=True),
         DestinationExistsError, r"notes\.txt is not a postbc demo set", "refused (FileExistsError)"),
    Case("write_lerobot: overwrite a user directory",
         lambda t: write_lerobot(format_demos(), user_directory(t), overwrite=True), DestinationExistsError,
         r"mine is not a LeRobot dataset \(no meta/info\.json\)", "refused (FileExistsError)"),
    Case("write_lerobot: overwrite a folder with another tool's meta/info.json",
         lambda t: write_lerobot(format_demos(), foreign_info_json(t), overwrite=True), DestinationExistsError,
         r"mine is not a LeRobot dataset \(meta/info\.json records no codebase_version\)", "deleted the folder"),
    Case("write_minari: overwrite a user directory",
         lambda t: write_minari(format_demos(), "mine-v0", root=user_file(t / "mine-v0").parent.parent, overwrite=True),
         DestinationExistsError, r"mine-v0 is not a Minari dataset \(no data/metadata\.json\)",
         "refused (DemoFileError)"),
    Case("evaluate: NaN actions", lambda t: evaluate(nan_policy(), counting_env(), 2, progress=False), ValueError,
         r"evaluate: the policy's 'action' holds non-finite values at step 0 of episode 0", "a valid-looking 0%"),
    Case("evaluate: an action turning NaN mid-run",
         lambda t: evaluate(nan_at_step_2_of_episode_1(), counting_env(), 3, progress=False), ValueError,
         r"'action' holds non-finite values at step 2 of episode 1", "a valid-looking result"),
    Case("evaluate: num_episodes -2", lambda t: evaluate(nan_policy(), counting_env(), -2, progress=False),
         ValueError, r"evaluate: num_episodes must be an integer >= 1, got -2", "success -0.0, CI (2.09, 0.0)"),
    Case("evaluate: num_episodes 0", lambda t: evaluate(nan_policy(), counting_env(), 0, progress=False),
         ValueError, r"evaluate: num_episodes must be an integer >= 1, got 0", "ZeroDivisionError"),
    Case("save_demos: a full disk (ENOSPC on write)", save_demos_on_a_full_disk, OSError,
         r"ENOSPC: no space left on the device while writing the demo set \(12 rows\) \(.*/d\)",
         "SIGBUS on a real full disk (exit 135, no message), its staging folder left filling the disk"),
    Case("save_checkpoint: a full disk (ENOSPC on write)", checkpoint_on_a_full_disk, OSError,
         r"ENOSPC: no space left on the device while writing .*/ckpt\.pt", "RuntimeError 'unexpected pos' from "
         "torch's zip writer"),
    Case("atomic_write_json (a run file): a full disk", run_file_on_a_full_disk, OSError,
         r"ENOSPC: .*run/result\.json", "OSError [Errno 28] naming no file"),
    Case("write_minari: a full disk (HDF5's errno 28)", minari_on_a_full_disk, OSError,
         r"ENOSPC: no space left on the device while writing Minari dataset 'mine-v0' \(.*/mine-v0\)",
         "h5py's ValueError 'Unable to synchronously create dataset (... errno = 28 ...)'"),
    Case("write_lerobot: a full disk (ENOSPC from pyarrow)", lerobot_on_a_full_disk, OSError,
         r"ENOSPC: no space left on the device while writing the LeRobot dataset \(2 episodes\) \(.*/lerobot\)",
         "pyarrow's OSError 'Error writing bytes to file' naming neither ENOSPC nor the dataset"),
    Case("read_robomimic: a mask listing a demo twice", robomimic_mask_listing_a_demo_twice, DemoFileError,
         r"d\.hdf5: 'mask/train' lists 'demo_0' more than once", "read the demo twice, silently"),
    Case("write_robomimic: a filter key naming an episode twice",
         lambda t: write_robomimic(format_demos(), t / "d.hdf5", filter_keys={"train": [0, 1, 0]}), ValueError,
         r"filter key 'train' names episode 0 more than once", "wrote the mask"),
    Case("read_minari: a wrong total_steps", minari_with_a_wrong_total_steps, DemoFileError,
         r"data/metadata\.json records total_steps = 99, but the episodes in data/main_data\.hdf5 hold 6", "loaded"),
    Case("load_demos: checksums removed from the header, then a bit flip",
         lambda t: load_demos(flip_a_bit_after_dropping_the_checksums(t), retries=0), DemoFileError,
         r"header\.json: no checksum for key 'observation', though the set was written by a postbc that records them",
         "loaded the flipped bit"),
    Case("load_demos: a set of an older postbc (no checksums, no write_id)",
         an_older_set_without_checksums_loads_with_a_warning, None,
         "loads, with a warning that a corrupted data file cannot be detected", "loaded without a word"),
    Case("read_lerobot: a data_path outside the dataset folder", lerobot_data_path_outside_the_dataset, DemoFileError,
         r"info\.json: data_path '\.\./outside/.*' leads to '\.\./outside/.*', outside the dataset folder",
         "read the files outside"),
    Case("atomic writes: a 245-character file name", a_245_character_name, None,
         "written (the temporary sibling's name is shortened)", "OSError: File name too long (the temporary's name)"),
    Case("atomic writes: rewriting a 0644 file, creating new files", rewrites_keep_the_mode, None,
         "an existing file or demo folder keeps its mode; new ones get the umask's default",
         "0644 became 0600; new files 0600, new demo folders 0700"),
    Case("atomic writes: a symbolic link to a file", write_through_a_symlink, None,
         "written through: the link's target gets the new content, the link stays", "replaced the link by a file"),
    Case("save_demos: overwrite through a symbolic link", demos_through_a_symlink, DestinationExistsError,
         r"link is not a postbc demo set \(a symbolic link\); refusing", "refused (the same)"),
    Case("stage cache: a truncated policy.pt with its DONE marker", a_truncated_cached_policy_is_rebuilt, None,
         "rebuilt, with a warning naming the stage folder", "raw zip error on every run, never rebuilt"),
    Case("demo_buffer: float64 demos", float64_demos_are_cast, None,
         "cast to float32, with a warning naming the keys", "raw dtype mismatch in pretrain (Double and Float)"),
    Case("Normalizer.fit: demo actions 5x outside the action box", actions_outside_the_box, None,
         "kept, with a warning naming the key and the max |a|", "normalized silently"),
    Case("recipe run: a config that fails its checks (env.gamma=1.5)", a_failed_check_leaves_nothing, ValueError,
         r"env.gamma: need a value in \(0.0, 1.0\], got 1.5", "failed after the demos and pretraining, leaving a run "
         "dir that blocked the corrected rerun (\"already holds a run\"); now nothing is created"),
    Case("demo_buffer: an empty demo set", lambda t: demo_buffer(demos(0), batch_size=4), ValueError,
         r"demo_buffer: the demos have no rows", "raw TorchRL size error at the first sample"),
    Case("IsotropicNoise: sigma NaN", lambda t: IsotropicNoise(float("nan")), ValueError,
         r"IsotropicNoise: sigma must be a finite number >= 0, got nan", "refused (the same)"),
    Case("PosteriorNoise: alpha inf", lambda t: PosteriorNoise(float("inf")), ValueError,
         r"PosteriorNoise: alpha must be a finite number >= 0, got inf", "refused (the same)"),
    Case("PosteriorEnsemble.fit: an empty demo set",
         lambda t: PosteriorEnsemble(3, 2, num_members=2).fit(demos(0), steps=2, progress=False), ValueError,
         r"PosteriorEnsemble.fit: the demos have no rows \(batch size \(0,\)\)", "raw RuntimeError from random_"),
    Case("PosteriorEnsemble.fit: lr inf",
         lambda t: PosteriorEnsemble(3, 2, num_members=2).fit(demos(), steps=2, lr=float("inf"), progress=False),
         ValueError, r"PosteriorEnsemble.fit: lr must be a finite number > 0, got inf",
         "FloatingPointError naming no setting"),
    *[Case(f"recipe config: {override}", lambda t, o=override: recipe_config(o), ValueError, names, before)
      for override, names, before in [
          ("eval.episodes=0", r"eval.episodes: need an integer >= 1, got 0", "ZeroDivisionError after pretraining"),
          ("eval.points=0", r"eval.points: need an integer >= 1", "ZeroDivisionError after pretraining"),
          ("posterior.steps=-5", r"posterior.steps: need an integer >= 1, got -5", "UnboundLocalError"),
          ("finetune.env_steps=-64", r"finetune.env_steps: need an integer >= 0", "exit 0, nothing done"),
          ("seeds=[]", r"seeds: need a non-empty list", "exit 0, nothing done"),
          ("seeds=[abc]", r"seeds\[0\]: Value 'abc' of type 'str' could not be converted to Integer",
           "error not naming seed"),
          ("demos.num=abc", r"demos.num: Value 'abc' of type 'str' could not be converted to Integer",
           "new with the typed schema"),
          ("+demos.nmu=3", r"demos.nmu: Key 'nmu' not in 'DemosConfig'", "new with the typed schema: a misspelt key"),
          ("seeds=[-1]", r"seeds: every seed must be an integer >= 0, got -1", "new"),
          ("pretrain.method=[]", r"pretrain.method: empty list", "exit 0, nothing done"),
          ("posterior.alpha=nan", r"posterior.alpha: need a finite number >= 0, got nan", "NaN policy cached as done"),
          ("pretrain.sigma=-0.1", r"pretrain.sigma: need a finite number >= 0", "silently trained"),
          ("policy.action_steps=8", r"policy.action_steps \(8\) must be <= policy.horizon", "caught after pretraining"),
          ("finetune.dppo.actor_lr=0", r"finetune.dppo.actor_lr: need a finite number > 0, got 0",
           "DPPO ran with a frozen actor"),
          ("finetune.best_of_n.expectile=1.5", r"finetune.best_of_n.expectile: need a value in \(0.0, 1.0\), got 1.5",
           "completed silently"),
          ("finetune.best_of_n.num_qvalue_nets=0", r"finetune.best_of_n.num_qvalue_nets: need an integer >= 1",
           "completed silently"),
          ("finetune.best_of_n.base_rounds=-1", r"finetune.best_of_n.base_rounds: need an integer >= 0",
           "completed silently"),
          ("eval.split=demo", r"eval.split: 'demo' is not one of .*diagnostic_demo_split", "evaluated on the demos"),
          ("env.gamma=1.5", r"env.gamma: need a value in \(0.0, 1.0\], got 1.5", "failed after pretraining"),
          ("threads=0", r"threads: need an integer >= 1, got 0", "error not naming the key"),
          ("loss.tau_target=2", r"finetune.best_of_n.tau: need a value in \(0.0, 1.0\], got 2.0 \(set by the "
           r"deprecated key loss.tau_target\)", "error not naming the key"),
          ("finetune.best_of_n.tau=0", r"finetune.best_of_n.tau: need a value in \(0.0, 1.0\], got 0.0",
           "new: loss.tau_target, renamed"),
          ("finetune.dsrl.tau=1.5", r"finetune.dsrl.tau: need a value in \(0.0, 1.0\], got 1.5", "refused (the same)"),
          ("finetune.best_of_n.lr=0", r"finetune.best_of_n.lr: need a finite number > 0, got 0.0",
           "new: optim.lr, renamed (refused the same)"),
          ("finetune.dsrl.lr=inf", r"finetune.dsrl.lr: need a finite number > 0, got inf",
           "new: optim.lr, renamed (refused the same)"),
          ("pretrain.lr=0", r"pretrain.lr: need a finite number > 0, got 0.0", "refused by pretrain() after the demos"),
          ("posterior.lr=-1", r"posterior.lr: need a finite number > 0, got -1.0",
           "refused by PosteriorEnsemble.fit after the demos"),
          ("finetune.filtered_bc.lr=0", r"finetune.filtered_bc.lr: need a finite number > 0",
           "failed after pretraining"),
          ("replay_buffer.size=0", r"replay_buffer.size: need an integer >= 1, got 0", "failed after pretraining"),
          ("finetune.dppo.num_epochs=0", r"finetune.dppo.num_epochs: need an integer >= 1, got 0",
           "failed after pretraining"),
          ("finetune.dsrl.warmup_steps=-1", r"finetune.dsrl.warmup_steps: need an integer >= 0, got -1",
           "refused (the same)"),
          ("posterior.beta=1.5", r"posterior.beta: need a share in \[0, 1\], got 1.5", "refused (the same)"),
          ("posterior.covariance=low", r"posterior.covariance: 'low' is not one of \('full', 'diag'\)",
           "refused by PosteriorEnsemble after the demos"),
          ("demos.format=csv", r"demos.format: 'csv' is not one of", "refused by read_demos"),
          ("finetune.best_of_n.aggregate=max", r"finetune.best_of_n.aggregate: 'max' is not one of",
           "failed after pretraining"),
          ("device=tpu", r"device: 'tpu' is not one of auto, cpu, cuda, cuda:N, mps", "new key"),
          ("finetune.dsrl.utd_ratio=0", r"finetune.dsrl.utd_ratio: need a value in \(0.0, inf\)", "no update ran"),
      ]],
]  # fmt: skip


def recipe_config(override: str):
    from postbc import pipeline
    from tests.test_recipes import compose_cfg

    return pipeline.check_config(compose_cfg([override]))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_named(case: Case, tmp_path: Path):
    if case.error is None:
        case.run(tmp_path)
        return
    with pytest.raises(case.error, match=case.names):
        case.run(tmp_path)


@pytest.mark.parametrize("writer", sorted(WRITERS))
@pytest.mark.parametrize("kind", ["file", "folder"])
def test_every_writer_leaves_what_is_not_its_own_format_as_it_was(writer: str, kind: str, tmp_path: Path):
    destination = tmp_path / "root" / "mine-v0"  # a Minari id too
    if kind == "file":
        user_file(destination.parent, destination.name)
    else:
        user_file(destination)
    before = file_hashes(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match=str(destination)):
            WRITERS[writer](destination, overwrite=overwrite)
    assert file_hashes(tmp_path) == before
    assert sorted(p.name for p in destination.parent.iterdir()) == [destination.name]


@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_every_writer_replaces_its_own_format_only_when_asked(writer: str, tmp_path: Path):
    destination = tmp_path / ("demos.hdf5" if writer == "write_robomimic" else "demos-v0")
    WRITERS[writer](destination)
    with pytest.raises(DestinationExistsError, match=r"already exists.*pass overwrite=True"):
        WRITERS[writer](destination)
    WRITERS[writer](destination, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == [destination.name]  # nothing left beside it


@pytest.mark.parametrize("writer", sorted(set(WRITERS) - {"write_robomimic"}))
def test_every_folder_writer_fills_an_empty_folder(writer: str, tmp_path: Path):
    (tmp_path / "empty-v0").mkdir()
    WRITERS[writer](tmp_path / "empty-v0")
    assert any((tmp_path / "empty-v0").iterdir())


def test_a_refused_overwrite_keeps_the_users_files(tmp_path: Path):
    mine = user_directory(tmp_path)
    with pytest.raises(FileExistsError):
        save_demos(demos(), mine, overwrite=True)
    assert (mine / "f.txt").read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_a_dead_writers_checkpoint_temporary_is_removed_by_the_next_save(tmp_path: Path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".ckpt.pt.pid{int(dead.stdout)}.abc.tmp"
    stale.write_bytes(b"half a checkpoint")
    alive = tmp_path / f".ckpt.pt.pid{os.getpid()}.mine.tmp"  # this process's own: left alone
    alive.write_bytes(b"in use")
    save_checkpoint({"step": 1}, tmp_path / "ckpt.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["ckpt.pt", alive.name])


def test_a_dead_writers_demo_staging_is_removed_by_the_next_save(tmp_path: Path):
    import subprocess
    import sys

    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)  # fmt: skip
    staging = tmp_path / f".demos.pid{dead}.abc"
    (staging / "data").mkdir(parents=True)  # a save_demos killed mid-write
    save_demos(demos(), tmp_path / "other")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other"]


def test_a_diverging_pretraining_keeps_finite_weights(tmp_path: Path):
    loss = NaNLoss()
    with pytest.raises(FloatingPointError):
        pretrain(loss, demo_buffer(demos(), batch_size=4), steps=5, progress=False)
    assert torch.isfinite(loss.w).all()


@pytest.fixture
def full_disk(tmp_path: Path):
    """A real 1 MiB filesystem (a tmpfs: root and a working ``mount`` needed, as in CI; skipped elsewhere)."""
    import subprocess

    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=False)


def test_save_demos_on_a_real_full_disk_names_enospc_and_removes_its_staging(full_disk: Path):
    n = 60_000  # 11 MB of rows for a 1 MiB disk
    rows = TensorDict(observation=torch.randn(n, 39), action=torch.rand(n, 4), episode=torch.arange(n) // 100,
                      batch_size=[n])  # fmt: skip
    read, write = os.pipe()
    child = os.fork()  # in a child: a write through a memory map ends it with SIGBUS, not this test run
    if child == 0:
        code = 0
        try:
            save_demos(rows, full_disk / "demos")
        except OSError as err:
            os.write(write, str(err).encode())
            code = 3
        finally:
            os._exit(code)
    os.close(write)
    with os.fdopen(read) as f:
        message = f.read()
    _, status = os.waitpid(child, 0)
    assert os.waitstatus_to_exitcode(status) == 3, f"exit {os.waitstatus_to_exitcode(status)} (-7: SIGBUS)"
    assert "ENOSPC" in message and str(full_disk / "demos") in message, message
    assert list(full_disk.iterdir()) == [], "the staging folder was left filling the disk"


def test_a_checkpoint_or_run_file_on_a_real_full_disk_names_enospc_and_keeps_the_old_file(full_disk: Path):
    from postbc.files import atomic_write_json

    save_checkpoint({"w": torch.ones(3)}, full_disk / "ckpt.pt")
    atomic_write_json(full_disk / "result.json", {"success": 0.5})
    with pytest.raises(OSError, match=rf"ENOSPC: .*\({full_disk}/ckpt\.pt\)") as raised:
        save_checkpoint({"w": torch.ones(600_000)}, full_disk / "ckpt.pt")  # 2.4 MB
    assert raised.value.errno == errno.ENOSPC
    with pytest.raises(OSError, match=rf"ENOSPC: .*\({full_disk}/result\.json\)"):
        atomic_write_json(full_disk / "result.json", {"curve": list(range(300_000))})
    assert sorted(p.name for p in full_disk.iterdir()) == ["ckpt.pt", "result.json"], "a temporary was left behind"
    assert torch.equal(load_checkpoint(full_disk / "ckpt.pt")["w"], torch.ones(3))
    assert json.loads((full_disk / "result.json").read_text()) == {"success": 0.5}


def test_the_dataset_writers_on_a_real_full_disk_name_enospc_and_remove_their_staging(full_disk: Path):
    n = 60_000  # 11 MB of rows for a 1 MiB disk
    obs = torch.randn(n, 39)
    nxt = obs.clone()
    nxt[:-1] = obs[1:]  # within each 100-row episode, the next observation is the following one
    ends = (torch.arange(n) % 100 == 99).unsqueeze(-1)
    rows = TensorDict(observation=obs, action=torch.rand(n, 4), episode=torch.arange(n) // 100,
                      next=TensorDict(observation=nxt, reward=torch.zeros(n, 1), done=ends, truncated=ends,
                                      terminated=torch.zeros_like(ends), batch_size=[n]),
                      batch_size=[n])  # fmt: skip
    # write_minari refuses before HDF5 starts (after a failed HDF5 write minari leaves handles that crash the exit)
    with pytest.raises(OSError, match=rf"ENOSPC: .*Minari dataset 'ns/x-v0' \(~19\.1 MiB of arrays, 1\.0 MiB free\) "
                                      rf"\({full_disk}/m/ns/x-v0\)") as raised:
        write_minari(rows, "ns/x-v0", root=full_disk / "m")
    assert raised.value.errno == errno.ENOSPC
    assert [p.name for p in (full_disk / "m" / "ns").iterdir()] == ["namespace_metadata.json"], "staging left"
    with pytest.raises(OSError, match=rf"ENOSPC: .*LeRobot dataset \(600 episodes\) \({full_disk}/l\)"):
        write_lerobot(rows, full_disk / "l")
    assert sorted(p.name for p in full_disk.iterdir()) == ["m"], "the LeRobot staging folder was left behind"


PAGE = Path(__file__).resolve().parent.parent / "docs" / "reliability.md"


def reliability_page() -> str:
    """``docs/reliability.md``, the table of ``CASES`` (``python -m tests.test_bad_inputs > docs/reliability.md``)."""

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = [
        "# Reliability: bad inputs",
        "",
        "<!-- generated by `python -m tests.test_bad_inputs > docs/reliability.md`; tests/test_bad_inputs.py checks "
        "that it matches -->",
        "",
        "Each row is a bad input built the way a user would, in `tests/test_bad_inputs.py` (`CASES`), which checks the "
        "behaviour on every run: an error of the given type whose message matches the pattern (it names the key, "
        "file, step or setting at fault), or, where the input is handled, what holds afterwards. *Before* is what "
        "happened before the fix.",
        "",
        "| case | before | after |",
        "|---|---|---|",
    ]
    for c in CASES:
        after = c.names if c.error is None else f"{c.error.__name__} naming `{c.names}`"
        lines.append(f"| {cell(c.id)} | {cell(c.before)} | {cell(after)} |")
    return "\n".join(lines) + "\n"


def test_the_docs_page_is_the_case_table():
    assert PAGE.read_text() == reliability_page(), "regenerate: python -m tests.test_bad_inputs > docs/reliability.md"


if __name__ == "__main__":  # the reliability page of the docs
    print(reliability_page(), end="")
