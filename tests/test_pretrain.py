import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.record.loggers import CSVLogger

from postbc import keys
from postbc.losses import DiffusionLoss
from postbc.modules import DiffusionPolicy
from postbc.train import load_checkpoint, pretrain, save_checkpoint
from postbc.train.pretrain import ema_decay, warmup_cosine
from postbc.transforms import IsotropicNoise
from tests.contract import box_normalizer

D, A, H = 3, 2, 2


def make_run(seed: int):
    """A fresh policy, loss and sigma-BC buffer (own sampler generator + own noise generator)."""
    torch.manual_seed(seed)
    norm = box_normalizer(D, A)
    policy = DiffusionPolicy(D, A, horizon=H, normalizer=norm, width=16, num_blocks=1)
    loss = DiffusionLoss(policy)
    loss.set_keys(action=keys.ACTION_TARGET)  # PostBC/sigma-BC: train on the noised target
    gen = torch.Generator().manual_seed(0)
    data = TensorDict(
        {
            keys.OBSERVATION: torch.rand(40, D, generator=gen) * 8 - 3,
            keys.ACTION: torch.rand(40, H, A, generator=gen) * 10,
            keys.ACTION_IS_PAD: torch.rand(40, H, generator=gen) < 0.2,
        },
        batch_size=[40],
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(40),
        sampler=RandomSampler(),
        batch_size=8,
        generator=torch.Generator().manual_seed(seed + 1),
        transform=IsotropicNoise(0.1, normalizer=norm, seed=seed + 2),
    )
    buffer.extend(data)
    return policy, loss, buffer


KW = dict(steps=30, lr=1e-3, warmup_steps=5, log_every=5, checkpoint_every=15, progress=False)


def test_resume_is_exact(tmp_path):
    policy, loss, buffer = make_run(0)
    logger = CSVLogger("run", log_dir=str(tmp_path / "logs"))
    stats = pretrain(loss, buffer, checkpoint=tmp_path / "a.pt", logger=logger, **KW)
    assert stats["step"] == 30 and not stats["stopped"] and stats["resumed_from"] is None
    assert {"loss_diffusion", "lr", "grad_norm", "ema_decay"} <= set(stats)
    reference = {k: v.clone() for k, v in policy.state_dict().items()}

    # run b: "killed" after step 15 (the checkpoint), then a fresh process state resumes
    _, loss_b, buffer_b = make_run(0)
    stopped = pretrain(loss_b, buffer_b, checkpoint=tmp_path / "b.pt", stop_after=15, **KW)
    assert stopped["stopped"] and stopped["step"] == 15
    policy_c, loss_c, buffer_c = make_run(7)  # other init, other generators, other global RNG
    torch.rand(100)
    buffer_c.sample()
    resumed = pretrain(loss_c, buffer_c, checkpoint=tmp_path / "b.pt", **KW)
    assert resumed["resumed_from"] == 15 and resumed["step"] == 30
    for k, v in policy_c.state_dict().items():
        assert torch.equal(v, reference[k]), f"resumed run differs at {k}"
    raw_a, raw_b = load_checkpoint(tmp_path / "a.pt")["model"], load_checkpoint(tmp_path / "b.pt")["model"]
    assert all(torch.equal(raw_a[k], raw_b[k]) for k in raw_a)

    # the policy holds the EMA weights, the checkpoint keeps the raw ones too
    ckpt = load_checkpoint(tmp_path / "a.pt")
    w = "backbone.net.inp.weight"
    assert torch.equal(policy.state_dict()[w], ckpt["ema"]["module.policy." + w])
    assert not torch.equal(policy.state_dict()[w], ckpt["model"]["policy." + w])
    assert ckpt["step"] == 30 and "_transforms" in ckpt["buffer"]

    # the CSV logger got the scalars
    scalars = os.listdir(tmp_path / "logs" / "run" / "scalars")
    assert "loss_diffusion.csv" in scalars and "lr.csv" in scalars


def test_no_ema_keeps_raw_weights(tmp_path):
    policy, loss, buffer = make_run(0)
    pretrain(loss, buffer, ema=False, checkpoint=tmp_path / "c.pt", **KW)
    raw = load_checkpoint(tmp_path / "c.pt")["model"]
    assert all(torch.equal(v, raw["policy." + k]) for k, v in policy.state_dict().items())


def test_schedules():
    assert ema_decay(0) == 0 and ema_decay(1) == 0
    assert abs(ema_decay(11) - (1 - 11**-0.75)) < 1e-12 and ema_decay(10**12) == 0.9999
    assert warmup_cosine(0, warmup_steps=10, total_steps=100) == 0
    assert warmup_cosine(10, warmup_steps=10, total_steps=100) == 1
    assert abs(warmup_cosine(100, warmup_steps=10, total_steps=100)) < 1e-12
    policy, loss, buffer = make_run(0)
    with pytest.raises(ValueError, match="steps"):
        pretrain(loss, buffer, steps=0)


def test_atomic_save_keeps_old_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    save_checkpoint({"step": 1}, path)

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        save_checkpoint({"step": 2}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert os.listdir(tmp_path) == ["ckpt.pt"], "the temporary file must be cleaned up"
    with pytest.raises(FileNotFoundError, match="nope"):
        load_checkpoint(tmp_path / "nope.pt")
