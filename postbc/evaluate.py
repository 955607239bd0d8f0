"""Roll a policy out and report its success rate with a Wilson 95% interval.

Success follows Meta-World's convention: an episode succeeds if ``("next", "success")`` is true at
any step. A chunk policy (``"action"`` ``[*B, H, A]``) is executed receding-horizon: the first
``action_steps`` actions of each chunk run through :class:`postbc.transforms.ExecuteChunk`, then the
policy is queried again.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from postbc import keys
from postbc.devices import OnDevice, module_device
from postbc.transforms.execute_chunk import chunk_env


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default).

    >>> [round(x, 3) for x in wilson_interval(8, 10)]
    [0.49, 0.943]
    >>> wilson_interval(0, 0)
    (0.0, 1.0)
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z**2 / n
    center = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return max(0.0, center - half), min(1.0, center + half)


class ChunkActor(TensorDictModuleBase):
    """Adapter: a chunk policy's ``[*B, H, A]`` action -> the first ``action_steps`` actions, flattened.

    The actor view of any postbc policy on an env with :class:`~postbc.transforms.ExecuteChunk`, whose
    action spec is the flat executed chunk ``[h * A]``. The policy's full chunk is kept under
    ``"action_chunk"`` for inspection.

    Example:
        >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv
        >>> from postbc.modules import DiffusionPolicy
        >>> from postbc.transforms import chunk_env
        >>> env = chunk_env(TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=8)), 2)
        >>> policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
        >>> td = env.rollout(10, ChunkActor(policy, action_steps=2))
        >>> td["action"].shape, env.action_spec.shape, td["action_chunk"].shape
        (torch.Size([4, 2]), torch.Size([2]), torch.Size([4, 4, 1]))
    """

    def __init__(self, policy, action_steps: int, *, action_key: NestedKey = keys.ACTION) -> None:
        super().__init__()
        self.policy, self.action_steps, self.action_key = policy, int(action_steps), action_key
        self.in_keys = list(getattr(policy, "in_keys", [keys.OBSERVATION]))
        self.out_keys = [action_key, "action_chunk"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict)
        chunk = out.get(self.action_key)  # (*B, H, A)
        if chunk.shape[-2] < self.action_steps:
            raise ValueError(
                f"policy chunk has {chunk.shape[-2]} actions, cannot execute action_steps={self.action_steps}"
            )
        out.set("action_chunk", chunk)
        return out.set(self.action_key, chunk[..., : self.action_steps, :].flatten(-2))  # (*B, h*A)


class FiniteActions(TensorDictModuleBase):
    """``policy``, checked: an action holding a NaN or an infinity raises, naming the key, step and episode.

    Steps count the policy's calls within the episode (0-based): env steps for a one-step policy, chunks
    for a chunk policy (:class:`ChunkActor`). :func:`evaluate` wraps its policy in this, so that a broken
    policy fails loudly instead of scoring a "valid" 0% (the env would have been stepped with NaN).

    Example:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> nan = TensorDictModule(lambda obs: obs * float("nan"), in_keys=["observation"], out_keys=["action"])
        >>> FiniteActions(nan)(TensorDict(observation=torch.ones(2)))
        Traceback (most recent call last):
        ...
        ValueError: evaluate: the policy's 'action' holds non-finite values at step 0 of episode 0 (nan)
    """

    def __init__(self, policy, *, action_key: NestedKey = keys.ACTION) -> None:
        super().__init__()
        self.policy, self.action_key = policy, action_key
        self.in_keys = list(getattr(policy, "in_keys", [keys.OBSERVATION]))
        self.out_keys = list(getattr(policy, "out_keys", [action_key]))
        self.episode, self.step = 0, 0

    def start_episode(self, episode: int) -> None:
        self.episode, self.step = int(episode), 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict)
        action = out.get(self.action_key)
        if action.is_floating_point() and not torch.isfinite(action).all():
            first = action[~torch.isfinite(action)].reshape(-1)[0].item()
            raise ValueError(f"evaluate: the policy's {self.action_key!r} holds non-finite values at step {self.step} "
                             f"of episode {self.episode} ({first})")  # fmt: skip
        self.step += 1
        return out


def _on_policy_device(policy, env: EnvBase):
    """``policy``, or :class:`~postbc.devices.OnDevice` around it when its parameters live off the env's device."""
    device = module_device(policy)
    env_device = env.device if env.device is not None else torch.device("cpu")
    return policy if device is None or device == env_device else OnDevice(policy, device)


def _policy_horizon(policy, env: EnvBase) -> int | None:
    """Chunk length of ``policy``'s action, or None for a one-step policy."""
    td = env.fake_tensordict()
    with torch.no_grad():
        action = policy(td.clone()).get(keys.ACTION)
    base = env.action_spec.shape
    if action.shape == base:
        return None
    if action.ndim == len(base) + 1 and action.shape[-1] == base[-1]:
        return int(action.shape[-2])
    raise ValueError(
        f"policy action shape {tuple(action.shape)} matches neither the env action {tuple(base)} nor a chunk"
    )


def evaluate(
    policy,
    env: EnvBase,
    num_episodes: int,
    *,
    seed: int = 0,
    action_steps: int | None = None,
    max_steps: int = 100_000,
    progress: bool = True,
    episode_info: Callable[[TensorDictBase], Any] | None = None,
) -> dict[str, Any]:
    """Success rate (Wilson 95% CI), mean return and episode lengths over ``num_episodes`` rollouts.

    Args:
        policy: a TensorDictModule writing ``"action"``, one step ``[A]`` or a chunk ``[H, A]``; when its
            parameters live on another device than the env (a GPU policy, a CPU env) it runs there and its
            action is handed back on the env's device (:class:`~postbc.devices.OnDevice`).
        env: an unbatched TorchRL env reporting ``("next", "success")``; evaluate on held-out
            configurations (``make_env(..., configs="eval")``), never on the demos' own.
        num_episodes: rollouts.
        seed: ``env.set_seed(seed)`` before the first episode.
        action_steps: actions executed per chunk (default: the whole chunk).
        max_steps: guard for envs without a step limit (base-env steps).
        progress: tqdm bar.
        episode_info: called on each episode's rollout (a ``[T]`` tensordict, one row per decision:
            per chunk when the policy outputs chunks); its values are returned, one per episode, under
            ``"episode_info"`` (what an analysis needs of each episode, without keeping the rollouts).

    Raises:
        ValueError: ``num_episodes`` is not an integer >= 1; the policy's action holds a NaN or an
            infinity (named: the key, the step and the episode), before the env is stepped with it;
            ``action_steps`` given for a one-step policy or longer than its chunk.

    Returns:
        dict with ``success_rate``, ``success_ci`` (low, high), ``num_episodes``, ``mean_return``,
        ``mean_length``, and per-episode ``successes``, ``returns``, ``lengths``, ``config_ids``
        (and ``episode_info`` when asked).

    Example:
        >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv
        >>> from torchrl.envs.utils import RandomPolicy
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=8))
        >>> result = evaluate(RandomPolicy(env.action_spec), env, 2, progress=False)
        >>> result["num_episodes"], result["lengths"]
        (2, [8, 8])
        >>> first = lambda rollout: rollout["observation"][0].tolist()  # any summary of an episode
        >>> len(evaluate(RandomPolicy(env.action_spec), env, 2, progress=False, episode_info=first)["episode_info"])
        2
    """
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, numbers.Integral) or num_episodes < 1:
        raise ValueError(f"evaluate: num_episodes must be an integer >= 1, got {num_episodes!r}")
    num_episodes = int(num_episodes)
    policy = _on_policy_device(policy, env)
    horizon = _policy_horizon(policy, env)
    if horizon is not None:
        steps = horizon if action_steps is None else action_steps
        env = _with_chunks(env, steps)
        policy = ChunkActor(policy, steps)
    elif action_steps not in (None, 1):
        raise ValueError(f"action_steps={action_steps} given, but the policy outputs single actions")
    policy = FiniteActions(policy)
    env.set_seed(seed)
    successes, returns, lengths, configs, infos = [], [], [], [], []
    with torch.no_grad():
        for episode in tqdm(range(num_episodes), desc="evaluating", disable=not progress, leave=False):
            policy.start_episode(episode)
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            nxt = rollout.get(keys.NEXT)
            success_key = keys.SUCCESS
            successes.append(bool(nxt.get(success_key).any()) if success_key in nxt.keys() else False)
            returns.append(float(nxt.get(keys.REWARD).sum()))
            if keys.EXECUTED_STEPS in nxt.keys():
                lengths.append(int(nxt.get(keys.EXECUTED_STEPS).sum()))
            else:
                lengths.append(int(rollout.shape[0]))
            if keys.CONFIG_ID in rollout.keys():
                configs.append(int(rollout.get(keys.CONFIG_ID)[0].item()))
            if episode_info is not None:
                infos.append(episode_info(rollout))
    k = sum(successes)
    extra = {"episode_info": infos} if episode_info is not None else {}
    return {
        "success_rate": k / num_episodes,
        "success_ci": wilson_interval(k, num_episodes),
        "num_episodes": num_episodes,
        "mean_return": sum(returns) / num_episodes,
        "mean_length": sum(lengths) / num_episodes,
        "successes": successes,
        "returns": returns,
        "lengths": lengths,
        "config_ids": configs,
        **extra,
    }


def _with_chunks(env: EnvBase, action_steps: int) -> EnvBase:
    """``env`` with an :class:`ExecuteChunk` appended, without modifying the caller's env."""
    if isinstance(env, TransformedEnv):
        chunked = TransformedEnv(env.base_env, env.transform.clone(), auto_unwrap=False)
    else:
        chunked = TransformedEnv(env, auto_unwrap=False)
    return chunk_env(chunked, action_steps, gamma=1.0)


@contextlib.contextmanager
def keeping_threads(threads: int | None = None) -> Iterator[None]:
    """Run the block, then set torch's intra-op thread count back to ``threads`` (default: its value on entry).

    Closing a TorchRL batched env (``SerialEnv``, ``ParallelEnv``) that owns its workers, directly or through a
    collector's ``shutdown()``, sets the count to ``min(the count at torchrl's import, current + num_workers)``:
    in a process that runs with one thread (one process per core beside other jobs) every later update then runs
    on two threads that fight the other processes for the cores (measured here: success-filtered BC's updates
    ~10x slower after one ``SerialEnv`` of 20 configurations had closed, two such processes on two cores). Every
    close of a batched env in the library goes through here (:func:`close_keeping_threads`,
    :meth:`postbc.train.driver.CollectorFinetuner.close`).

    Example:
        >>> before = torch.get_num_threads()
        >>> with keeping_threads():
        ...     torch.set_num_threads(before + 1)  # what a batched env's close does
        >>> torch.get_num_threads() == before
        True
    """
    threads = torch.get_num_threads() if threads is None else int(threads)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def close_keeping_threads(env: EnvBase) -> None:
    """``env.close()`` inside :func:`keeping_threads`: the process keeps its torch thread count.

    Example:
        >>> from torchrl.envs import SerialEnv
        >>> from postbc.envs.bandit import ContextualBandit
        >>> before = torch.get_num_threads()
        >>> env = SerialEnv(2, ContextualBandit)
        >>> _ = env.reset()
        >>> close_keeping_threads(env)
        >>> torch.get_num_threads() == before
        True
    """
    with keeping_threads():
        env.close()


def solved_within(
    policy,
    env: EnvBase,
    tries: int,
    *,
    seed: int = 0,
    max_steps: int = 1_000_000,
    progress: bool = True,
) -> dict[str, Any]:
    """Per configuration, the first of ``tries`` episodes that succeeds: coverage, batched and early-stopped.

    ``env`` is a batched env (e.g. ``SerialEnv``) whose sub-env ``i`` always plays configuration ``i``; the
    configurations run side by side (one batched policy call per step for all of them) and each stops at
    its first success or after ``tries`` failed episodes: its later steps are skipped (TorchRL's partial
    steps, ``"_step"``), so a solved configuration costs no more simulation. The policy must write the
    env's own action (on a chunk env: :class:`ChunkActor` over a chunk policy, or a noise policy before
    :class:`~postbc.transforms.noise_to_action.NoiseToAction`); it runs under the caller's exploration type
    (sample it: ``set_exploration_type(ExplorationType.RANDOM)``).

    Early stopping gives "solved within k tries", the share of configurations whose first success is among
    their first k episodes, not the unbiased pass@k estimator of n > k rollouts per configuration
    (:func:`postbc.metrics.pass_at`); for one configuration both estimate ``1 - (1 - p)^k``, but only this one
    stops early.

    Args:
        policy: a TensorDictModule writing the env's action for the whole batch.
        env: a batched TorchRL env (batch ``[N]``) reporting ``("next", "success")``, one configuration per sub-env.
        tries: episodes per configuration at most.
        seed: ``env.set_seed(seed)`` before the first reset.
        max_steps: guard on the batched steps (env calls) for envs without a step limit.
        progress: tqdm bar over the configurations that are done.

    Returns:
        dict with ``first_success`` (per configuration: the 0-based index of its first successful episode, or
        None), ``solved_within`` (``{k: share of configurations solved within k tries}`` for k = 1, 2, 4, ...
        up to ``tries``), ``ceiling`` (solved within ``tries``), ``episodes`` (per configuration, episodes run)
        and ``steps`` (batched env calls).

    Example:
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from postbc.envs.bandit import ContextualBandit
        >>> env = SerialEnv(3, [lambda c=c: ContextualBandit(max_steps=2, configs=[c]) for c in range(3)])
        >>> out = solved_within(RandomPolicy(env.action_spec), env, 8, progress=False)
        >>> len(out["first_success"]), sorted(out["solved_within"]), 0.0 <= out["ceiling"] <= 1.0
        (3, [1, 2, 4, 8], True)
    """
    if isinstance(tries, bool) or not isinstance(tries, numbers.Integral) or tries < 1:
        raise ValueError(f"solved_within: tries must be an integer >= 1, got {tries!r}")
    if len(env.batch_size) != 1:
        raise ValueError(f"solved_within: env must be batched along one dim (one configuration per sub-env), got "
                         f"batch_size {tuple(env.batch_size)}")  # fmt: skip
    n = int(env.batch_size[0])
    first: list[int | None] = [None] * n
    episodes = torch.zeros(n, dtype=torch.long)
    succeeded = torch.zeros(n, dtype=torch.bool)  # within the current episode
    active = torch.ones(n, dtype=torch.bool)
    never = torch.zeros(n, dtype=torch.bool)  # an env that reports no success
    policy = FiniteActions(policy)
    env.set_seed(seed)
    steps = 0
    bar = tqdm(total=n, desc="solved within", disable=not progress, leave=False)
    with torch.no_grad():
        td = env.reset()
        while bool(active.any()) and steps < max_steps:
            td = policy(td)
            td.set("_step", active.clone())  # done configurations are not stepped (TorchRL's partial steps)
            stepped, td = env.step_and_maybe_reset(td)
            steps += 1
            nxt = stepped.get(keys.NEXT)
            success = nxt.get(keys.SUCCESS).reshape(n) if keys.SUCCESS in nxt.keys() else never
            done = nxt.get(keys.DONE).reshape(n)
            succeeded |= success & active
            for i in torch.nonzero(done & active).flatten().tolist():
                if succeeded[i] and first[i] is None:
                    first[i] = int(episodes[i])
                episodes[i] += 1
                succeeded[i] = False
                if first[i] is not None or episodes[i] >= tries:
                    active[i] = False
                    bar.update(1)
            td.pop("_step", None)
    bar.close()
    ks = [k for k in (2**j for j in range(tries.bit_length() + 1)) if k <= tries]
    if ks[-1] != tries:
        ks.append(int(tries))
    return {
        "first_success": first,
        "solved_within": {k: sum(f is not None and f < k for f in first) / n for k in ks},
        "ceiling": sum(f is not None for f in first) / n,
        "episodes": episodes.tolist(),
        "steps": steps,
    }
