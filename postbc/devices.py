"""Where modules live and how data crosses devices: the ``device=`` arguments of :mod:`postbc.train`.

TorchRL's convention, followed by every training entry point: a ``device: torch.device | str | None = None``
argument; ``None`` keeps every module where its parameters already are (the CPU for a freshly built one), so a
run without ``device`` is the run it was before the argument existed. Envs stay on the CPU; the policy, the
losses and the replay buffers live on ``device``, and the data crosses over at the policy
(:class:`OnDevice`, or TorchRL's ``Collector(policy_device=..., env_device=...)``).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import RegressionPolicy
    >>> policy = RegressionPolicy(3, 2, width=8, num_blocks=1)
    >>> module_device(policy), module_device(torch.nn.Identity()), as_device(None), as_device("cpu")
    (device(type='cpu'), None, None, device(type='cpu'))
    >>> actor = OnDevice(policy, "cpu")  # runs the policy on its device, hands the action back on the caller's
    >>> actor(TensorDict(observation=torch.zeros(4, 3), batch_size=[4]))["action"].shape
    torch.Size([4, 1, 2])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

DeviceLike = torch.device | str | int | None
"""What a ``device=`` argument accepts: a ``torch.device``, its name (``"cuda:0"``), an index, or ``None``."""


def as_device(device: DeviceLike) -> torch.device | None:
    """``torch.device(device)``, or ``None`` for ``None`` (the "leave it where it is" of every ``device=``)."""
    return None if device is None else torch.device(device)


def module_device(module, default: DeviceLike = None) -> torch.device | None:
    """The device of ``module``'s first parameter (else its first buffer), or ``default`` if it has neither.

    >>> module_device(torch.nn.Linear(2, 2).to("meta"))
    device(type='meta')
    >>> module_device(object(), "cpu")
    device(type='cpu')
    """
    if isinstance(module, nn.Module):
        for tensors in (module.parameters(), module.buffers()):
            for t in tensors:
                return t.device
    return as_device(default)


def place(module: nn.Module, device: DeviceLike) -> torch.device | None:
    """Move ``module`` to ``device`` (in place, ``nn.Module.to``) unless ``device`` is None; return where it lives.

    >>> lin = torch.nn.Linear(2, 2)
    >>> place(lin, None), place(lin, "meta"), lin.weight.device
    (device(type='cpu'), device(type='meta'), device(type='meta'))
    """
    device = as_device(device)
    if device is not None:
        module.to(device)
    return module_device(module, device)


class OnDevice(TensorDictModuleBase):
    """Run ``module`` on ``device`` for callers whose data lives elsewhere (an env on the CPU, a GPU policy).

    The entries ``module`` reads (its ``in_keys``; all of them when it declares none) are copied to ``device``,
    ``module`` runs, and the entries it wrote (its ``out_keys``, else every new or changed entry) are written
    back to the input tensordict on the input's device (its ``device``, else the CPU). When both devices are
    the same, the call is ``module(tensordict)`` itself.

    Args:
        module: a TensorDict module (a policy, an actor).
        device: where ``module`` runs; ``None``: where its parameters are (CPU for a module without any).

    Keys read: ``module.in_keys``. Keys written: ``module.out_keys``.
    """

    def __init__(self, module, device: DeviceLike = None) -> None:
        super().__init__()
        self.module = module
        self.device = as_device(device) if device is not None else module_device(module, "cpu")
        self.in_keys = list(getattr(module, "in_keys", []))
        self.out_keys = list(getattr(module, "out_keys", []))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        home = tensordict.device if tensordict.device is not None else torch.device("cpu")
        if home == self.device:
            return self.module(tensordict)
        inputs = tensordict.select(*self.in_keys, strict=False) if self.in_keys else tensordict.copy()
        out = self.module(inputs.to(self.device))
        written = out.select(*self.out_keys, strict=False) if self.out_keys else out
        return tensordict.update(written.to(home))
