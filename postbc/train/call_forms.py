"""The finetuners' one call convention, and the old call forms they still take with a ``DeprecationWarning``.

Every finetuning entry point of :mod:`postbc.train` is built from the same kinds of inputs, in this order:

.. code-block:: text

    finetune_dsrl(env, eval_env, actor, loss, schedule, *, frames_per_batch=1, batch_size=..., buffer_size=..., ...)
    finetune_best_of_n(env, actor, loss, schedule, *, frames_per_batch=250, replay_buffer=None,
                       buffer_size=None, batch_size=None, seed=None, eval_env=None, device=None, ...)
    finetune_dppo(env, loss, schedule, *, frames_per_batch=250, seed=None, eval_env=None, device=None, ...)
    finetune_filtered_bc(env, loss, schedule, *, demos=None, episodes_per_round=20, eval_env=None, ...)

* ``env``, first and positional: the TorchRL env the finetuner collects in (the chunk env, ``base +
  ExecuteChunk(h)``, for Best-of-N and DPPO; the noise-action env for DSRL; the base env for filtered BC);
* then its modules: the actor where the finetuner needs one beside its loss (Best-of-N's ``BestOfNActor``,
  DSRL's noise actor; DPPO's actor is ``loss.actor_network``, filtered BC's policy ``loss.policy``), then the loss;
* then a :class:`~postbc.train.FinetuneSchedule` (positional or ``schedule=``);
* everything else by keyword: ``eval_env``, ``logger``, ``device``, the collection (``frames_per_batch``,
  ``seed``) and the replay buffer (``buffer_size`` and ``batch_size``, or a prebuilt ``replay_buffer=``, e.g.
  an offline-to-online buffer holding the demos).

The finetuner builds its own TorchRL ``Collector`` from ``env`` (:func:`~postbc.train.driver.finetune_collector`
for Best-of-N and DPPO; DSRL through :func:`~postbc.distributed.make_collector`; filtered BC rolls whole
episodes out with ``env.rollout``) and its replay buffer (:func:`~postbc.train.dsrl_replay.make_replay_buffer`).
``finetune_dsrl`` keeps its ``eval_env`` second and positional (its form since its first version).

The old forms (a collector passed where the env now goes: ``finetune_best_of_n(actor, loss, collector,
replay_buffer, schedule)``, ``finetune_dppo(loss, collector, schedule)``; the loss before the env:
``finetune_filtered_bc(loss, env, demos, schedule)``) still run, unchanged, and warn naming the new form;
:func:`old_call_form` dispatches them:

>>> import warnings
>>> from torch import nn
>>> def legacy(module, thing):
...     return ("old", thing)
>>> @old_call_form("finetune_x", old="module, thing", new="env, module", legacy=legacy)
... def finetune_x(env, module):
...     return ("new", env)
>>> with warnings.catch_warnings(record=True) as caught:
...     warnings.simplefilter("always")
...     finetune_x(nn.Linear(1, 1), "collector"), finetune_x("env", nn.Linear(1, 1))
(('old', 'collector'), ('new', 'env'))
>>> str(caught[0].message)
'finetune_x(module, thing) is deprecated: call finetune_x(env, module)'
>>> len(caught)
1
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Iterable

from torch import nn
from torchrl.envs import EnvBase

__all__ = ["is_old_call", "old_call_form"]


def is_old_call(args: tuple, kwargs: dict, old_keywords: Iterable[str] = ()) -> bool:
    """Whether a finetuner's call is in an old form: its first positional input is a module (a loss or an actor)
    and not an env, or it names one of ``old_keywords`` (e.g. ``collector=``)."""
    if any(k in kwargs for k in old_keywords):
        return True
    return bool(args) and isinstance(args[0], nn.Module) and not isinstance(args[0], EnvBase)


def old_call_form(
    caller: str, *, old: str, new: str, legacy: Callable, old_keywords: Iterable[str] = ()
) -> Callable[[Callable], Callable]:
    """Decorate a finetuner so that a call in its old form (:func:`is_old_call`) runs ``legacy`` instead, with a
    ``DeprecationWarning`` ``"<caller>(<old>) is deprecated: call <caller>(<new>)"``.

    The decorated function keeps its own signature (``inspect.signature`` follows ``__wrapped__``);
    ``legacy`` takes the old form's arguments as they were.
    """
    old_keywords = tuple(old_keywords)

    def decorate(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if is_old_call(args, kwargs, old_keywords):
                warnings.warn(f"{caller}({old}) is deprecated: call {caller}({new})", DeprecationWarning, stacklevel=2)
                return legacy(*args, **kwargs)
            return fn(*args, **kwargs)

        wrapper.legacy = legacy  # the old form's implementation, for tests
        return wrapper

    return decorate
