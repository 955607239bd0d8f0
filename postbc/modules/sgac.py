"""Self-guidance and adaptive chunking (SGAC, So et al. 2025) around a diffusion or flow policy.

Two changes to how a chunk policy runs, neither of which retrains it:

- **Self-guidance.** Every denoising (or flow) step follows
  ``eps~ = (1 + w) eps(x_k, k, o_t) - w eps(x_k, k, o_{t-d})``: the prediction under the current
  observation, pushed away from what the observation of ``d`` steps ago explains (the paper reads it as
  suppressing actions better suited to a stale observation). ``w = 0`` is the plain sampler.
- **Adaptive chunking.** The actor keeps a queue (the rest of the chunk it is executing) and samples a
  candidate chunk every ``sample_every`` steps. Where the candidate's first ``r`` actions agree with the
  ``r`` queued ones (cosine similarity of the flattened ``[r * A]`` vectors, normalized units, at least
  ``threshold``), the queue goes on; below it, the candidate replaces the queue. An empty queue (or an
  episode start) always takes a fresh chunk. ``threshold = -1`` never replaces, so no candidate is
  sampled and the actor is plain open-loop execution of whole chunks; ``threshold > 1`` always
  replaces, i.e. receding-horizon execution with replanning every ``sample_every`` steps.

The actor serves one action per env step and keeps its state in the tensordict (queue, its length, the
last ``d`` observations), cleared at an episode start (``is_init`` from an
:class:`~torchrl.envs.InitTracker`), so rollouts and collectors carry it; it runs batched or unbatched.
:attr:`SelfGuidedChunkActor.network_calls` counts the denoiser's forward passes per batch element (a
guided step is 2), for the compute per decision that the paper compares with bidirectional decoding;
:attr:`~SelfGuidedChunkActor.candidates` and :attr:`~SelfGuidedChunkActor.replacements` count the candidates
compared with a queue and those that replaced it (per batch element).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from postbc import keys
from postbc.modules.base import acting_deterministically
from postbc.modules.diffusion import DiffusionPolicy
from postbc.modules.flow import FlowPolicy


def chunk_cosine(candidate: torch.Tensor, queued: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
    """Cosine similarity ``[*B]`` of the first ``remaining`` actions of ``candidate`` and of ``queued`` ``[*B, H, A]``.

    Only the overlap counts: the queue's ``r = remaining`` actions still to run and the candidate's first
    ``r`` (``remaining`` int ``[*B]``). Zero vectors have similarity 0.

    >>> c = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [5.0, 5.0]]])
    >>> q = torch.tensor([[[1.0, 0.0], [0.0, -1.0], [9.0, 9.0]]])
    >>> chunk_cosine(c, q, torch.tensor([1])), chunk_cosine(c, q, torch.tensor([2]))
    (tensor([1.]), tensor([0.]))
    """
    steps = torch.arange(candidate.shape[-2], device=candidate.device)  # (H,)
    overlap = (steps < remaining.unsqueeze(-1)).unsqueeze(-1).to(candidate.dtype)  # (*B, H, 1)
    a, b = (candidate * overlap).flatten(-2), (queued * overlap).flatten(-2)  # (*B, H*A)
    return torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-12)


class SelfGuidedChunkActor(TensorDictModuleBase):
    """SGAC: self-guided sampling + cosine-gated replacement of the queued chunk; one action per env step.

    Args:
        policy: a :class:`~postbc.modules.DiffusionPolicy` or :class:`~postbc.modules.FlowPolicy`.
        guidance: ``w`` of the self-guided direction (0: plain sampling).
        delay: ``d``: the stale observation is the one of ``d`` env steps ago (the first one early in an
            episode).
        threshold: the cosine similarity below which a candidate replaces the queue (-1: never).
        sample_every: env steps between candidates (1: every step).
        action_key: the env's action key.

    Keys read: the policy's observation key, ``"is_init"``; kept between steps: ``"sgac_queue"``
    ``[*B, H, A]`` (normalized units), ``"sgac_left"`` int64 ``[*B, 1]`` and ``"sgac_stale"``
    ``[*B, d, D]`` (the last ``d`` observations, oldest first). Writes ``action_key`` ``[*B, A]``.

    Example:
        >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
        >>> actor = SelfGuidedChunkActor(policy, guidance=0.5, delay=2, threshold=0.9)
        >>> env.rollout(6, actor)["action"].shape
        torch.Size([6, 1])
        >>> actor.network_calls > 0
        True
    """

    def __init__(
        self,
        policy,
        *,
        guidance: float = 0.0,
        delay: int = 1,
        threshold: float = 0.9,
        sample_every: int = 1,
        action_key: NestedKey = keys.ACTION,
    ) -> None:
        super().__init__()
        if not isinstance(policy, (DiffusionPolicy, FlowPolicy)):
            raise TypeError(f"SelfGuidedChunkActor: needs a DiffusionPolicy or FlowPolicy, got {type(policy).__name__}")
        if delay < 1 or sample_every < 1:
            raise ValueError(f"SelfGuidedChunkActor: delay and sample_every must be >= 1, got {delay}, {sample_every}")
        self.policy, self.guidance, self.delay = policy, float(guidance), int(delay)
        self.threshold, self.sample_every = float(threshold), int(sample_every)
        self.action_key, self.observation_key = action_key, policy.observation_key
        steps = policy.num_inference_steps if isinstance(policy, DiffusionPolicy) else policy.num_steps
        self.passes_per_chunk = steps * (2 if self.guidance != 0 else 1)  # a guided step is 2 denoiser passes
        self.in_keys = [self.observation_key, "is_init", "sgac_queue", "sgac_left", "sgac_stale", "sgac_age"]
        self.out_keys = [action_key, "sgac_queue", "sgac_left", "sgac_stale", "sgac_age"]
        self.network_calls = self.candidates = self.replacements = 0

    def _sample(self, obs_n: torch.Tensor, stale_n: torch.Tensor) -> torch.Tensor:
        """A normalized chunk ``[*B, H, A]`` from the policy's own sampler, self-guided by ``stale_n``."""
        # as GBCPolicy.forward: TorchRL's deterministic mode takes the initial noise's mode, w = 0
        noise = obs_n.new_zeros((*obs_n.shape[:-1], *self.policy.chunk_shape)) if acting_deterministically() else None
        self.network_calls += self.passes_per_chunk
        return self.policy.act_normalized(obs_n, noise, guidance=self.guidance, stale_obs=stale_n)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not tensordict.batch_dims:  # an unbatched env: run as a batch of one
            return tensordict.update(self.forward(tensordict.unsqueeze(0)).squeeze(0))
        policy, batch = self.policy, tensordict.batch_size
        obs_n = policy.normalize_obs(tensordict.get(self.observation_key))  # (*B, D)
        queue, left = tensordict.get("sgac_queue", None), tensordict.get("sgac_left", None)
        stale, age = tensordict.get("sgac_stale", None), tensordict.get("sgac_age", None)
        if queue is None or left is None or stale is None or age is None:
            queue = obs_n.new_zeros((*batch, *policy.chunk_shape))  # (*B, H, A)
            left = torch.zeros((*batch, 1), dtype=torch.int64, device=obs_n.device)
            stale = obs_n.unsqueeze(-2).expand(*batch, self.delay, obs_n.shape[-1]).clone()  # (*B, d, D)
            age = torch.zeros((*batch, 1), dtype=torch.int64, device=obs_n.device)
        start = tensordict.get("is_init", None)
        if start is not None:  # a new episode: empty queue, stale observations = the first one
            start = start.reshape(*batch, 1)
            left = left * ~start
            age = age * ~start
            stale = torch.where(start.unsqueeze(-1), obs_n.unsqueeze(-2), stale)  # (*B, d, D)
        stale_n = stale[..., 0, :]  # (*B, D): o_{t-d}
        empty = left.squeeze(-1) <= 0  # (*B,)
        due = (age.squeeze(-1) % self.sample_every == 0) & ~empty  # a candidate may replace the queue
        if self.threshold > -1 and bool(due.any()):
            candidate = self._sample(obs_n, stale_n)  # (*B, H, A)
            agree = chunk_cosine(candidate, queue, left.squeeze(-1))
            replace = due & (agree < self.threshold)
            self.candidates += int(due.sum())
            self.replacements += int(replace.sum())
            queue = torch.where(replace.reshape(*batch, 1, 1), candidate, queue)
            left = torch.where(replace.reshape(*batch, 1), policy.horizon, left)
        if bool(empty.any()):  # the chunk that an empty queue needs
            fresh = self._sample(obs_n, stale_n)
            queue = torch.where(empty.reshape(*batch, 1, 1), fresh, queue)
            left = torch.where(empty.reshape(*batch, 1), policy.horizon, left)
        action = policy.to_env_action(queue[..., :1, :]).squeeze(-2)  # (*B, A): the queue's head
        queue = torch.cat([queue[..., 1:, :], queue[..., -1:, :]], dim=-2)  # (*B, H, A): popped, tail repeated
        stale = torch.cat([stale[..., 1:, :], obs_n.unsqueeze(-2)], dim=-2)  # (*B, d, D): o_t joins
        tensordict.set(self.action_key, action)
        tensordict.set("sgac_queue", queue)
        tensordict.set("sgac_left", left - 1)
        tensordict.set("sgac_stale", stale)
        return tensordict.set("sgac_age", age + 1)
