"""Atomic checkpoint files that load without running code, and RNG-state capture, so that a killed run resumes exactly.

A checkpoint is written to a temporary file in the destination's directory, flushed and fsynced,
then moved over the destination with ``os.replace`` (atomic on POSIX): a crash mid-write leaves
the previous checkpoint intact, never a truncated one. The temporary file's name carries its
writer's pid; the next save into the same directory removes those of writers that are gone (a
``kill -9`` mid-write leaves no file behind for long).

Loading never runs code from the file: :func:`load_checkpoint` reads with ``torch.load(...,
weights_only=True)``, whose unpickler builds only tensors, numbers, strings, bytes, ``None`` and plain
containers (dict, ``OrderedDict``, list, tuple) and refuses any other Python object. So that a
checkpoint needs nothing else, :func:`save_checkpoint` first converts what is not plain into tagged
plain dicts (``{"__postbc__": kind, ...}``), and :func:`load_checkpoint` rebuilds them, recursively:

===============================  ======================================================================
in the state                     in the file
===============================  ======================================================================
a ``TensorDict`` (any depth)     its batch size, device and entries (nested TensorDicts tagged in turn;
                                 a lazy stack comes back as one ``TensorDict``)
a numpy array or scalar          its dtype, shape and raw bytes (a ``uint8`` tensor); e.g. the numpy RNG
a replay-buffer storage          only its filled rows (``"_len"`` of a ``TensorStorage.state_dict()``);
                                 loading pads it back to its capacity with zeros, rows that no sampler
                                 reads before they are written again
===============================  ======================================================================

Anything else (a module, a generator, a lambda, a set) makes :func:`save_checkpoint` raise, naming
where it sits in the state, before a file is written. Why not ``torch.serialization.add_safe_globals``
for the TensorDict and numpy classes instead: unpickling those goes through their reconstruction
functions, which set arbitrary attributes and call further globals, so allowing them would widen what
a crafted file can make the unpickler do; the conversion keeps the allowlist at torch's default.
Files written before this conversion (a pickled TensorDict or numpy array inside) are refused with
an error that names the file and the objects it asks for: they cannot be read safely, and there is no
fallback for them.

Example:
    >>> import os, tempfile, torch
    >>> from tensordict import TensorDict
    >>> path = os.path.join(tempfile.mkdtemp(), "ckpt.pt")
    >>> save_checkpoint({"step": 3, "w": torch.ones(2), "batch": TensorDict(x=torch.zeros(4, 1), batch_size=[4])}, path)
    >>> ckpt = load_checkpoint(path)
    >>> ckpt["step"], type(ckpt["batch"]).__name__, ckpt["batch"].batch_size
    (3, 'TensorDict', torch.Size([4]))
    >>> state = rng_state(); a = torch.rand(2); set_rng_state(state); torch.equal(a, torch.rand(2))
    True
"""

from __future__ import annotations

import logging
import os
import pickle
import random
from collections import OrderedDict
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase, is_non_tensor

from postbc.files import atomic_write

log = logging.getLogger(__name__)

TAG = "__postbc__"  # the key that marks a converted object in a checkpoint file
_PLAIN = (type(None), bool, int, float, complex, str, bytes, torch.dtype, torch.device, torch.Size)
_STORAGE_KEYS = {"_storage", "initialized", "_len"}  # a torchrl TensorStorage.state_dict()


class UnsafeCheckpointError(RuntimeError):
    """A checkpoint file asks for Python objects beyond tensors and plain containers; nothing in it was run."""


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> None:
    """Write ``state`` to ``path`` atomically (:func:`postbc.files.atomic_write`), in the plain form (module doc).

    Raises:
        TypeError: ``state`` holds an object that a checkpoint cannot hold (named by where it sits).
        ValueError: a dict in ``state`` has a ``"__postbc__"`` key of its own.
    """
    plain = _encode(state, "state")
    atomic_write(path, lambda f: torch.save(plain, f))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, without running any code from the file.

    Args:
        path: the file.
        map_location: where its tensors go (``torch.load``'s); TensorDicts that had a device get this one.

    Returns:
        the state as saved: TensorDicts, numpy arrays and replay-buffer storages rebuilt.

    Raises:
        FileNotFoundError: no file at ``path``.
        UnsafeCheckpointError: the file asks for other Python objects (written by an older postbc, which
            pickled TensorDicts and numpy arrays, or made to run code on load); names them and the file.
        RuntimeError: a truncated, damaged or foreign file (names it).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}")
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        needed = _unsafe_globals(path)
        if needed:
            raise UnsafeCheckpointError(
                f"{path}: not a readable checkpoint: it asks for the Python objects {needed}, which a checkpoint "
                "of save_checkpoint never holds (a file of an older postbc version, or one made to run code when "
                "loaded); nothing in it was run. Move it away to start over"
            ) from err
        raise RuntimeError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from err
    except Exception as err:  # torch raises several types on a damaged file
        raise RuntimeError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from err
    device = None if map_location is None else torch.device(map_location)
    try:
        return _decode(raw, device)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise RuntimeError(f"{path}: not a readable checkpoint (a damaged {TAG!r} entry: {err!r})") from err


def _unsafe_globals(path: str) -> list[str]:
    """The globals a file's pickle asks for beyond ``weights_only``'s allowlist (read, never run)."""
    try:
        return sorted(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # noqa: BLE001 - a file too damaged to list them
        return []


def _encode(obj: Any, where: str) -> Any:
    """``obj`` as tensors and plain containers; ``where`` names it in errors (``state['a'][0]``)."""
    if type(obj) in _PLAIN:  # exact types: a subclass (an IntEnum, numpy's float64) would pickle its class
        return obj
    if isinstance(obj, torch.Tensor):
        if type(obj) in (torch.Tensor, torch.nn.Parameter):
            return obj
        return obj.as_subclass(torch.Tensor)  # e.g. a MemoryMappedTensor: its values, not its file
    if isinstance(obj, TensorDictBase) and not is_non_tensor(obj):
        td = obj if type(obj) is TensorDict else obj.to_tensordict()
        data = {}
        for key, value in td.items():
            if is_non_tensor(value):
                if not isinstance(value, NonTensorData):
                    raise TypeError(f"save_checkpoint: {where}[{key!r}] is a stack of non-tensor data; a checkpoint "
                                    "holds non-tensor entries of one value only")  # fmt: skip
                data[key] = {TAG: "NonTensorData", "data": _encode(value.data, f"{where}[{key!r}]"),
                             "batch_size": list(value.batch_size)}  # fmt: skip
            else:
                data[key] = _encode(value, f"{where}[{key!r}]")
        device = None if td.device is None else str(td.device)
        return {TAG: "TensorDict", "batch_size": list(td.batch_size), "device": device, "data": data}
    if isinstance(obj, (np.ndarray, np.generic)):
        arr = np.asarray(obj)
        if arr.dtype.hasobject:
            raise TypeError(f"save_checkpoint: {where} is a numpy array of Python objects; a checkpoint holds numbers")
        raw = torch.frombuffer(bytearray(np.ascontiguousarray(arr).tobytes()), dtype=torch.uint8)
        return {TAG: "ndarray", "dtype": arr.dtype.str, "shape": list(arr.shape), "scalar": isinstance(obj, np.generic),
                "data": raw}  # fmt: skip
    if type(obj) in (dict, OrderedDict):
        if TAG in obj:
            raise ValueError(f"save_checkpoint: {where} has a {TAG!r} key, the mark of a converted object")

        def encode(key, value):
            return _encode(value, f"{where}[{key!r}]")

        def encode_attribute(name, value):
            return _encode(value, f"{where}.{name}")

        if _is_partial_storage(obj):  # only the filled rows; a clone, as a view would save all of them
            rows, inner = int(obj["_len"]), obj["_storage"]
            kept = inner[:rows].clone() if torch.is_tensor(inner) else _like(inner, lambda k, v: v[:rows].clone())
            storage = {TAG: "StorageRows", "capacity": _leading_dim(inner), "data": encode("_storage", kept)}
            return _like(obj, lambda k, v: storage if k == "_storage" else encode(k, v), encode_attribute)
        return _like(obj, encode, encode_attribute)
    if type(obj) in (list, tuple):
        return type(obj)(_encode(v, f"{where}[{i}]") for i, v in enumerate(obj))
    raise TypeError(
        f"save_checkpoint: {where} is a {type(obj).__module__}.{type(obj).__qualname__}; a checkpoint holds only "
        "tensors, TensorDicts, numpy arrays and scalars, numbers, strings, bytes, None and dicts, lists and tuples"
    )


def _like(mapping: dict, convert, convert_attribute=None) -> dict:
    """A dict of ``mapping``'s type holding ``convert(key, value)`` of its items, and its attributes (a state
    dict's ``_metadata``: module versions, a TensorDict's batch sizes), through ``convert_attribute`` if given."""
    out = type(mapping)((k, convert(k, v)) for k, v in mapping.items())
    for name, value in getattr(mapping, "__dict__", {}).items():
        setattr(out, name, convert_attribute(name, value) if convert_attribute is not None else value)
    return out


def _leading_dim(storage: Any) -> int | None:
    """The common first dimension of a storage's tensor(s), or None if it has none."""
    tensors = [storage] if torch.is_tensor(storage) else list(storage.values())
    if not tensors or not all(torch.is_tensor(t) and t.ndim >= 1 for t in tensors):
        return None
    dims = {t.shape[0] for t in tensors}
    return dims.pop() if len(dims) == 1 else None


def _is_partial_storage(state: dict) -> bool:
    """Whether ``state`` is a replay-buffer storage's state dict with rows past its ``_len`` (never read)."""
    if set(state) != _STORAGE_KEYS or state["initialized"] is not True or type(state["_len"]) is not int:
        return False
    inner = state["_storage"]
    if not (torch.is_tensor(inner) or type(inner) in (dict, OrderedDict)):
        return False
    capacity = _leading_dim(inner)
    return capacity is not None and 0 <= state["_len"] < capacity


def _decode(obj: Any, device: torch.device | None) -> Any:
    if type(obj) in (dict, OrderedDict):
        kind = obj.get(TAG)
        if kind is None:
            return _like(obj, lambda k, v: _decode(v, device), lambda k, v: _decode(v, device))
        if kind == "TensorDict":
            stored = obj["device"]
            if stored is not None and device is not None:
                stored = device  # the tensors are where map_location put them
            out = TensorDict({}, batch_size=obj["batch_size"], device=stored)
            for key, value in obj["data"].items():
                if type(value) is dict and value.get(TAG) == "NonTensorData":
                    out.set(key, NonTensorData(_decode(value["data"], device), batch_size=value["batch_size"]))
                else:
                    out.set(key, _decode(value, device))
            return out
        if kind == "ndarray":
            arr = np.frombuffer(obj["data"].numpy().tobytes(), dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
            return arr[()] if obj["scalar"] else arr.copy()
        if kind == "StorageRows":
            kept = _decode(obj["data"], device)
            capacity = int(obj["capacity"])
            if torch.is_tensor(kept):
                return _pad_rows(kept, capacity)
            return _like(kept, lambda k, v: _pad_rows(v, capacity))
        raise ValueError(f"unknown kind {kind!r}")
    if type(obj) in (list, tuple):
        return type(obj)(_decode(v, device) for v in obj)
    return obj


def _pad_rows(rows: torch.Tensor, capacity: int) -> torch.Tensor:
    out = torch.zeros((capacity, *rows.shape[1:]), dtype=rows.dtype, device=rows.device)
    out[: rows.shape[0]] = rows
    return out


def rng_state() -> dict[str, Any]:
    """The global RNG states of torch (CPU and CUDA), numpy and python ``random``."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def check_same_run(recorded: dict | None, now: dict, checkpoint, who: str, *, ignore: tuple[str, ...] = ()) -> None:
    """Refuse to resume ``checkpoint`` under settings other than the ones it was written with.

    ``recorded``: the settings the checkpoint holds (``None``: a checkpoint written before they were recorded,
    resumed as it is, with a warning); ``now``: this call's; ``ignore``: settings a resume may change. Raises
    ``ValueError`` naming every other setting that differs, with both values.

    Example:
        >>> check_same_run({"lr": 1e-3}, {"lr": 1e-3}, "c.pt", "pretrain")
        >>> check_same_run({"lr": 1e-3}, {"lr": 1e-2}, "c.pt", "pretrain")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: pretrain: c.pt was written by a run with other settings (lr: 0.001 -> 0.01); resume ...
    """
    if recorded is None:
        log.warning("%s: %s records no settings (an older checkpoint); resumed without checking them", who, checkpoint)
        return
    changed = [k for k in sorted(set(recorded) | set(now)) if k not in ignore and recorded.get(k) != now.get(k)]
    if changed:
        what = "; ".join(f"{k}: {recorded.get(k)!r} -> {now.get(k)!r}" for k in changed)
        raise ValueError(f"{who}: {checkpoint} was written by a run with other settings ({what}); resume with the "
                         "same settings, or move the checkpoint away to start over")  # fmt: skip
