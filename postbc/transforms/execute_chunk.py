"""Execute a whole action chunk as one env step (the chunk-level MDP of DSRL, DPPO and Best-of-N).

One decision of a chunk policy is ``h`` base-env steps. :class:`ExecuteChunk` turns the env's action
into a flat chunk ``[h * A]`` (flat, so stock TorchRL actors, MLPs and critics work on it), runs the
sub-steps, and reports one transition:

* reward ``R = sum_{k < h'} gamma^k r_k`` over the ``h'`` sub-steps actually executed,
* ``success`` (and any flag named in ``any_keys``, e.g. a collision) OR-ed over the sub-steps,
* ``"executed_steps"`` ``h'`` (so a value target can discount the bootstrap by ``gamma^h'``),
* done/terminated/truncated of the last executed sub-step: like TorchRL's ``MultiAction``, the rest
  of a chunk is skipped once a sub-step ends the episode (it uses the same ``"_step"`` skip).

The transforms appended before it (StepCounter, DoubleToFloat, ...) see every sub-step; the ones
appended after it (a reward scale, an observation normalization, a time feature, DSRL's
:class:`~postbc.transforms.NoiseToAction`) see every chunk, including one that the episode ends inside
(TorchRL skips the env's transforms on a skipped step, so :class:`ExecuteChunk` runs those ones itself
on the chunk's last executed sub-step). :func:`chunk_env` builds the chunk env that way: every
finetuner and recipe of postbc uses it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, Transform

from postbc import keys


class ExecuteChunk(Transform):
    """Env transform: a flat chunk action ``[action_steps * A]`` runs ``action_steps`` base steps.

    Args:
        action_steps: actions executed per env step (h).
        gamma: discount applied inside the chunk to the summed reward.
        action_key: the base env's action key (default "action"): a flat chunk in, one action per sub-step
            to the base env.
        reward_key: the base env's reward key (default "reward"), summed with the discount over the sub-steps.
        success_key: the base env's success key (default "success"), OR-ed over the sub-steps.
        executed_key: where the number of executed sub-steps is written (int64 ``[1]``).
        any_keys: more boolean keys of the base env's ``"next"`` that the chunk reports OR-ed over its
            sub-steps, as it does ``success`` (otherwise a key reports the chunk's last sub-step).

    Works on unbatched envs; for several envs, append it to each one before batching them
    (``SerialEnv(n, lambda: make_env(...).append_transform(ExecuteChunk(4, 0.99)))``).

    Example:
        >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=10))
        >>> env.append_transform(ExecuteChunk(action_steps=4, gamma=0.9))
        TransformedEnv(...)
        >>> env.action_spec.shape
        torch.Size([4])
        >>> td = env.rollout(10)
        >>> td["next", "executed_steps"].flatten().tolist(), td["next", "step_count"].flatten().tolist()
        ([4, 4, 2], [4, 8, 10])
    """

    def __init__(
        self,
        action_steps: int,
        gamma: float = 1.0,
        *,
        action_key: NestedKey = keys.ACTION,
        reward_key: NestedKey = keys.REWARD,
        success_key: NestedKey = keys.SUCCESS,
        executed_key: NestedKey = keys.EXECUTED_STEPS,
        any_keys: Sequence[NestedKey] = (),
    ) -> None:
        if action_steps < 1:
            raise ValueError(f"action_steps must be >= 1, got {action_steps}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        super().__init__(
            in_keys=[], out_keys=[executed_key], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        self.action_steps = int(action_steps)
        self.gamma = float(gamma)
        self.action_key, self.reward_key = action_key, reward_key
        self.success_key, self.executed_key = success_key, executed_key
        self.any_keys = tuple(any_keys)
        self._carry: tuple[torch.Tensor, dict, int] | None = None

    # ---- specs -------------------------------------------------------------------------------
    def _base_action_spec(self):
        return self.parent.full_action_spec[self.action_key]

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        leaf = action_spec[self.action_key]
        if leaf.ndim != 1:
            raise ValueError(f"ExecuteChunk needs a flat base action [A], got spec shape {tuple(leaf.shape)}")
        shape = torch.Size([self.action_steps * leaf.shape[-1]])
        if isinstance(leaf, Bounded):
            low = leaf.space.low.repeat(self.action_steps)  # (h*A,) time-major, like flatten_chunk
            high = leaf.space.high.repeat(self.action_steps)
            action_spec[self.action_key] = Bounded(
                low, high, shape=shape, dtype=leaf.dtype, device=leaf.device
            )
        else:
            action_spec[self.action_key] = Unbounded(shape=shape, dtype=leaf.dtype, device=leaf.device)
        input_spec["full_action_spec"] = action_spec
        return input_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        """A bounded per-step reward ``[lo, hi]`` becomes the range of its discounted sum over 1 ... h steps."""
        leaf = reward_spec[self.reward_key]
        if isinstance(leaf, Bounded):
            low, high = leaf.space.low, leaf.space.high
            total = sum(self.gamma**k for k in range(self.action_steps))  # the weight of h equal rewards
            reward_spec[self.reward_key] = Bounded(
                low=torch.where(low < 0, low * total, low), high=torch.where(high > 0, high * total, high),
                shape=leaf.shape, dtype=leaf.dtype, device=leaf.device,
            )  # fmt: skip
        return reward_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.executed_key] = Unbounded(
            shape=(1,), dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec

    # ---- stepping ----------------------------------------------------------------------------
    def _or_keys(self) -> list:
        """The flags OR-ed over a chunk's sub-steps: ``success`` where the env has it, and ``any_keys``."""
        present = self.parent.full_observation_spec.keys(True)
        missing = [k for k in self.any_keys if k not in present]
        if missing:
            raise KeyError(f"ExecuteChunk: any_keys {missing} are not in the env's observation spec")
        return [k for k in (self.success_key, *self.any_keys) if k in present]

    def _later_transforms(self) -> list[Transform]:
        """The transforms after this one in its env, in the order the env runs them on a step.

        A step that the episode ends inside the chunk skips the env's last base step, and TorchRL then runs
        none of the env's transforms on it; :meth:`_end_inside` runs these ones itself. Transforms of an
        outer env (``TransformedEnv(env_with_chunk, ...)``) are not in the list: that env runs them.
        """
        later: list[Transform] = []
        node = self
        container = self.__dict__["_container"]() if self.__dict__.get("_container") is not None else None
        while isinstance(container, Compose):
            members = list(container.transforms)
            later.extend(members[members.index(node) + 1 :])
            node = container
            ref = container.__dict__.get("_container")
            container = ref() if ref is not None else None
        return later

    def _fold(self, carry: tuple, next_tensordict: TensorDictBase) -> TensorDictBase:
        """One sub-step's ``next`` with the chunk's totals up to it: reward, OR-ed flags, executed steps."""
        reward_sum, flags, executed = carry
        reward = next_tensordict.get(self.reward_key) * self.gamma**executed
        next_tensordict.set(self.reward_key, reward if reward_sum is None else reward_sum + reward)
        for key, flag in flags.items():
            next_tensordict.set(key, flag | next_tensordict.get(key))
        return next_tensordict.set(
            self.executed_key, torch.full((1,), executed + 1, dtype=torch.int64, device=reward.device)
        )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        parent = self.parent
        if parent.batch_size != torch.Size([]):
            raise RuntimeError(
                f"ExecuteChunk runs on unbatched envs (got batch_size {tuple(parent.batch_size)}); "
                "append it to each env before SerialEnv/ParallelEnv"
            )
        flat = tensordict.get(self.action_key)
        base_dim = self._base_action_spec().shape[-1]
        if flat.shape[-1] != self.action_steps * base_dim:
            raise ValueError(
                f"ExecuteChunk: action {self.action_key!r} has shape {tuple(flat.shape)}, "
                f"expected [{self.action_steps} * {base_dim}]"
            )
        chunk = flat.unflatten(-1, (self.action_steps, base_dim))  # (h, A)
        or_keys = self._or_keys()
        carry: tuple = (None, {}, 0)  # (discounted reward so far, OR-ed flags so far, sub-steps executed)
        td = tensordict
        for k in range(self.action_steps - 1):
            stepped = parent.step(td.set(self.action_key, chunk[k]))
            next_td = self._fold(carry, stepped.get(keys.NEXT))
            carry = (next_td.get(self.reward_key), {key: next_td.get(key) for key in or_keys}, k + 1)
            if parent.any_done(next_td):
                self._carry = None
                return self._end_inside(tensordict, stepped, next_td)
            td = parent.step_mdp(stepped)
        self._carry = carry
        return td.set(self.action_key, chunk[-1])

    def _end_inside(self, tensordict: TensorDictBase, stepped: TensorDictBase, next_td: TensorDictBase):
        """The episode ended at a sub-step before the chunk's last: skip the final base step.

        TorchRL builds a skipped step's ``next`` from the root entries of what the inverse transforms return,
        without running the env's transforms on it. So the transforms appended after this one run here on
        the last executed sub-step (a reward scale, an observation normalization, a time feature: whatever
        the env has), exactly once, and their outputs go to the root; the chunk's transition is then the
        same as if its last executed sub-step had been the chunk's last.
        """
        for transform in self._later_transforms():
            next_td = transform._step(tensordict, next_td)
        out = self.parent.step_mdp(stepped)
        out.update(next_td)
        out.set("_step", torch.zeros((), dtype=torch.bool, device=out.device))
        out.pop("_reset", None)
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        carry, self._carry = self._carry, None
        if carry is None:  # a skipped step never reaches here; this is a plain one-step chunk
            carry = (None, {}, 0)
        return self._fold(carry, next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._carry = None
        tensordict_reset.set(
            self.executed_key, torch.zeros((1,), dtype=torch.int64, device=tensordict_reset.device)
        )
        return tensordict_reset

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("ExecuteChunk is an env transform; it has no meaning in a replay buffer")


def chunk_env(
    env: EnvBase,
    action_steps: int,
    gamma: float = 1.0,
    *,
    any_keys: Sequence[NestedKey] = (),
    transforms: Sequence[Transform] = (),
) -> TransformedEnv:
    """The chunk-level env of a base env: one step executes ``action_steps`` actions, then ``transforms``.

    Appends :class:`ExecuteChunk` ``(action_steps, gamma, any_keys=any_keys)`` to ``env`` (wrapping it in a
    :class:`~torchrl.envs.TransformedEnv` if it is not one), then each of ``transforms`` in order: those
    see every chunk transition, one that the episode ends inside included (its reward scaled, its
    observations normalized, as for a full chunk). Returns the env (the same object when ``env`` is a
    ``TransformedEnv``, as ``append_transform`` does).

    Args:
        env: an unbatched env with a flat action ``[A]`` (batch chunk envs with ``SerialEnv`` of these).
        action_steps: actions executed per chunk step (``h``).
        gamma: per-step discount inside a chunk.
        any_keys: flags OR-ed over a chunk's sub-steps besides ``success`` (see :class:`ExecuteChunk`).
        transforms: transforms of the chunk-level MDP, e.g. ``RewardScaling``, ``NoiseToAction``.

    Example:
        >>> import torch
        >>> from torchrl.envs import RewardScaling
        >>> from postbc.envs.bandit import ContextualBandit
        >>> bandit = ContextualBandit(max_steps=6)  # sparse reward: -1 per step that misses
        >>> env = chunk_env(bandit, 4, transforms=[RewardScaling(loc=0.0, scale=0.1)])
        >>> miss = lambda td: td.set("action", (-bandit.target(td["observation"])).repeat(4))
        >>> td = env.rollout(5, miss)
        >>> rewards = [round(r, 3) for r in td["next", "reward"].flatten().tolist()]
        >>> td["next", "executed_steps"].flatten().tolist(), rewards
        ([4, 2], [-0.4, -0.2])
    """
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env, auto_unwrap=False)
    env.append_transform(ExecuteChunk(action_steps, gamma, any_keys=any_keys))
    for transform in transforms:
        env.append_transform(transform)
    return env
