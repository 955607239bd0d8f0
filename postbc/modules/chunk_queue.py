"""A policy's action chunks as an actor of a base env: one action per env step.

Every postbc policy writes a chunk ``[*B, H, A]`` under "action" (contract 1), and a TorchRL env
steps one action ``[*B, A]``: a policy handed to ``env.rollout`` or a ``Collector`` as is reaches
the simulator with a chunk where it expects one action. :func:`as_actor` is the one adapter for a
base env (action spec ``[A]``); what ``env.rollout``, ``Collector`` and TorchRL's wrappers accept:

* ``mode="queue"`` (default): :class:`ChunkQueueActor` samples a chunk, serves its first
  ``action_steps`` actions one per step, then samples the next one (at an episode start, from the
  env's :class:`~torchrl.envs.InitTracker`, too). These are the actions that
  :func:`postbc.evaluate.evaluate` executes through :class:`~postbc.transforms.ExecuteChunk`.
* ``mode="receding"``: :class:`FirstActionActor` samples a chunk at every step and executes its
  first action (stateless: no ``InitTracker`` needed; what ``queue`` with ``action_steps=1`` does).

The other chunk views, for the other kind of env: :class:`postbc.evaluate.ChunkActor` writes the first
``h`` actions flattened, ``[*B, h*A]``, for an env that executes a whole chunk per step
(:func:`postbc.transforms.chunk_env`, action spec ``[h*A]``); ``actor.chunk_policy()``
(:class:`~postbc.modules.dppo.ChunkPolicy`) turns a finetuning actor, which writes that flat chunk,
back into a policy writing ``[*B, H, A]``, which ``as_actor`` then takes.

A GBC policy called by ``env.rollout`` or a collector directly, on an env whose action spec is one
action, raises a ``ValueError`` that names :func:`as_actor` (see :meth:`postbc.modules.GBCPolicy.forward`).

TorchRL's :class:`~torchrl.modules.tensordict_module.actors.MultiStepActorWrapper` keeps a chunk in
the tensordict and hands out one action per step, replanning every ``replan_interval`` steps or at an
episode start (``is_init``). It indexes the chunk along the first dimension after the batch, so it
needs a batched env: on an unbatched one (``batch_size=[]``, e.g. a bare ``GymEnv``) its replanning
mask adds a batch dimension of 1 and the chunk's time dimension no longer lines up
(``RuntimeError: The action's time dimension (dim=0) doesn't match ...``). :class:`ChunkQueueActor` is
that wrapper with the missing case: an unbatched tensordict runs through it as a batch of one and comes
back unbatched, cache and counter included, so the same actor serves ``GymEnv(...)`` and
``SerialEnv(n, ...)`` alike. A call with no chunk queued (e.g. a shape probe on an env's
``fake_tensordict()``, whose ``is_init`` is False) starts one, where TorchRL's wrapper raises
"Cannot initialize the wrapper with partial is_init signal".

Example:
    >>> import torch
    >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv
    >>> from postbc.modules import DiffusionPolicy
    >>> policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
    >>> env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    >>> env.rollout(6, as_actor(policy, 2, env=env))["action"].shape   # one action [A] per step
    torch.Size([6, 1])
    >>> env.rollout(6, policy)
    Traceback (most recent call last):
    ...
    ValueError: DiffusionPolicy writes an action chunk of shape (4, 1) ([H, A]) ...
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from postbc import keys

MODES = ("queue", "receding")
INIT_KEY = "is_init"


class ChunkQueueActor(MultiStepActorWrapper):
    """:class:`~torchrl.modules.tensordict_module.actors.MultiStepActorWrapper` that also runs unbatched.

    Args: as TorchRL's wrapper: the chunk actor (e.g. a GBC policy writing "action" ``[*B, H, A]``),
    ``n_steps`` (its ``H``), ``replan_interval`` (actions executed per chunk, ``<= H``), ``action_keys``.
    The env needs an :class:`~torchrl.envs.InitTracker` so that a new episode starts a new chunk.
    :func:`as_actor` builds it from a policy.

    Keys written: the action ``[*B, A]``, the queued chunk ``"action_orig"`` ``[*B, H, A]`` and the
    step counter ``"counter"`` (TorchRL's names), carried from step to step by rollouts and collectors.

    Example:
        >>> import torch
        >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())   # unbatched: batch_size []
        >>> actor = ChunkQueueActor(policy, n_steps=4, replan_interval=2, action_keys=["action"])
        >>> env.rollout(6, actor)["action"].shape   # one action per step, as env.action_spec says
        torch.Size([6, 1])
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        queued = all(tensordict.get(key, None) is not None for key in self._actor_keys_map.values())
        if not queued and INIT_KEY in tensordict.keys():  # nothing to serve yet: this step starts a chunk
            tensordict.set(INIT_KEY, torch.ones_like(tensordict.get(INIT_KEY)))
        if tensordict.batch_dims:
            return super().forward(tensordict)
        batched = super().forward(tensordict.unsqueeze(0))  # (1,) a batch of one env
        return tensordict.update(batched.squeeze(0))  # () the action, the queued chunk and its counter


class FirstActionActor(TensorDictModuleBase):
    """Sample a chunk at every step and execute its first action (receding horizon, one action at a time).

    Stateless: nothing is carried between steps, so the env needs no ``InitTracker``.

    Args:
        policy: a TensorDict module writing ``action_key`` ``[*B, H, A]``.
        action_key: the policy's (and the env's) action key.
        chunk_key: where the sampled chunk ``[*B, H, A]`` is kept.

    Keys written: ``action_key`` ``[*B, A]`` and ``chunk_key`` ``[*B, H, A]``.

    >>> from tensordict import TensorDict
    >>> from postbc.modules import DiffusionPolicy
    >>> actor = FirstActionActor(DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=2))
    >>> td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
    >>> td["action"].shape, bool((td["action"] == td["action_chunk"][:, 0]).all())
    (torch.Size([5, 2]), True)
    """

    def __init__(self, policy, *, action_key: NestedKey = keys.ACTION, chunk_key: NestedKey = "action_chunk") -> None:
        super().__init__()
        self.policy, self.action_key, self.chunk_key = policy, action_key, chunk_key
        self.in_keys = list(getattr(policy, "in_keys", [keys.OBSERVATION]))
        self.out_keys = [action_key, chunk_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = self.policy(tensordict).get(self.action_key)  # (*B, H, A)
        if chunk.ndim != tensordict.batch_dims + 2:
            raise ValueError(
                f"FirstActionActor: the policy wrote {self.action_key!r} with shape {tuple(chunk.shape)} for a batch "
                f"of {tuple(tensordict.batch_size)}; expected a chunk [*B, H, A]"
            )
        tensordict.set(self.chunk_key, chunk)
        return tensordict.set(self.action_key, chunk[..., 0, :])  # (*B, A)


def chunk_length(policy) -> int | None:
    """``H`` of a chunk policy: its ``horizon``, or that of the policy inside a view (``chunk_policy()``)."""
    inner = getattr(policy, "actor", None)
    for obj in (policy, inner, getattr(inner, "policy", None), getattr(policy, "policy", None)):
        horizon = getattr(obj, "horizon", None)
        if horizon is not None:
            return int(horizon)
    return None


def as_actor(
    policy,
    action_steps: int | None = None,
    *,
    mode: str = "queue",
    env=None,
    horizon: int | None = None,
    action_key: NestedKey = keys.ACTION,
) -> TensorDictModuleBase:
    """An actor of a base env (action spec ``[A]``) from a chunk policy: one action ``[*B, A]`` per step.

    Args:
        policy: a TensorDict module writing ``action_key`` ``[*B, H, A]``: any GBC policy, or a
            finetuning actor's ``chunk_policy()`` view.
        action_steps: ``h``, actions executed per chunk before the next one is sampled (default ``H``);
            ``mode="receding"`` executes one (``None`` or 1).
        mode: ``"queue"`` (:class:`ChunkQueueActor`; the env needs an :class:`~torchrl.envs.InitTracker`)
            or ``"receding"`` (:class:`FirstActionActor`, stateless).
        env: if given, checked now: its action spec must be one action ``[A]`` (not a flat chunk
            ``[h*A]``: that env executes whole chunks, see :class:`postbc.evaluate.ChunkActor`) and, in
            ``"queue"`` mode, it must report ``"is_init"``.
        horizon: ``H``, when the policy does not say (no ``horizon`` attribute).
        action_key: the policy's and the env's action key.

    Returns:
        A TensorDict module for ``env.rollout(n, actor)``, ``Collector(env, actor, ...)`` or a TorchRL wrapper.

    Raises:
        ValueError: a bad ``mode`` / ``action_steps``, or an ``env`` the actor cannot drive (the message says why).
        TypeError: ``policy`` writes a flat chunk (a ``DiffusionChainActor`` / ``BestOfNActor``: pass
            ``actor.chunk_policy()``), or its chunk length is unknown (pass ``horizon``).

    Example:
        >>> from tensordict import TensorDict
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
        >>> type(as_actor(policy, 2)).__name__, type(as_actor(policy, mode="receding")).__name__
        ('ChunkQueueActor', 'FirstActionActor')
        >>> as_actor(policy, 5)
        Traceback (most recent call last):
        ...
        ValueError: as_actor: action_steps must be in [1, H=4], got 5
    """
    if mode not in MODES:
        raise ValueError(f"as_actor: mode must be one of {MODES}, got {mode!r}")
    if hasattr(policy, "chunk_policy"):
        raise TypeError(
            f"as_actor: {type(policy).__name__} writes a flat executed chunk [*B, h*A] (for an ExecuteChunk env); "
            "for a base env pass its chunk view, as_actor(actor.chunk_policy(...), action_steps)"
        )
    horizon = chunk_length(policy) if horizon is None else int(horizon)
    if horizon is None:
        raise TypeError(f"as_actor: cannot tell the chunk length H of {type(policy).__name__}; pass horizon=H")
    if mode == "receding":
        if action_steps not in (None, 1):
            raise ValueError(
                f"as_actor: mode='receding' executes one action per chunk; got action_steps={action_steps}"
            )
        actor = FirstActionActor(policy, action_key=action_key)
    else:
        action_steps = horizon if action_steps is None else int(action_steps)
        if not 1 <= action_steps <= horizon:
            raise ValueError(f"as_actor: action_steps must be in [1, H={horizon}], got {action_steps}")
        actor = ChunkQueueActor(policy, n_steps=horizon, replan_interval=action_steps, action_keys=[action_key])
    if env is not None:
        check_base_env(env, policy, mode=mode, action_key=action_key)
    return actor


def check_base_env(env, policy, *, mode: str = "queue", action_key: NestedKey = keys.ACTION) -> None:
    """Raise a ``ValueError`` saying why :func:`as_actor`'s actor cannot drive ``env`` (nothing if it can)."""
    actions = env.full_action_spec
    if action_key not in actions.keys(True):
        raise ValueError(f"as_actor: the env has no action {action_key!r}; its actions are "
                         f"{list(actions.keys(True, True))}")  # fmt: skip
    event = tuple(actions[action_key].shape[env.batch_dims :])
    action_dim = getattr(policy, "action_dim", None)
    if len(event) != 1 or (action_dim is not None and event != (int(action_dim),)):
        hint = ""
        if len(event) == 1 and action_dim is not None and event[0] % int(action_dim) == 0:
            h = event[0] // int(action_dim)
            hint = (f": it executes a chunk of {h} actions per step (ExecuteChunk); drive it with "
                    f"postbc.evaluate.ChunkActor(policy, {h}), or give as_actor the env without it")  # fmt: skip
        raise ValueError(f"as_actor: the env's action spec is {event}, not one action "
                         f"[A={action_dim if action_dim is not None else 'A'}]{hint}")  # fmt: skip
    if mode == "queue" and INIT_KEY not in env.observation_spec.keys(True):
        raise ValueError(
            "as_actor: mode='queue' needs the env to report 'is_init' so that an episode starts a new chunk: "
            "env.append_transform(torchrl.envs.InitTracker()), or use mode='receding'"
        )
