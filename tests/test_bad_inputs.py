"""Bad inputs give clear errors that name the key, file, step or setting at fault, and lose nothing.

One table: each case builds a bad input the way a user would and states the exception type and a
pattern its message must contain (the thing at fault). ``CASES`` is the table the reliability notes
are generated from (``python -m tests.test_bad_inputs``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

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
          ("finetune.best_of_n.num_qvalue_nets=0", r"finetune.best_of_n.num_qvalue_nets: need a value in \[1, inf\)",
           "completed silently"),
          ("finetune.best_of_n.base_rounds=-1", r"finetune.best_of_n.base_rounds: need a value in \[0, inf\)",
           "completed silently"),
          ("eval.split=demo", r"eval.split: 'demo' is not one of .*diagnostic_demo_split", "evaluated on the demos"),
          ("env.gamma=1.5", r"env.gamma: need a value in \(0.0, 1.0\], got 1.5", "failed after pretraining"),
          ("threads=0", r"threads: need a value in \[1, inf\), got 0", "error not naming the key"),
          ("loss.tau_target=2", r"loss.tau_target: need a value in \(0.0, 1.0\], got 2", "error not naming the key"),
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


if __name__ == "__main__":  # the case table of the reliability notes
    print("| case | before | after |\n|---|---|---|")
    for c in CASES:
        after = c.names if c.error is None else f"{c.error.__name__} naming `{c.names}`"
        print(f"| {c.id} | {c.before} | {after} |")
