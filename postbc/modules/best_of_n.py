"""Q-ranked Best-of-N: sample N chunks from a frozen GBC policy, execute the one a critic ranks highest.

For an observation ``s``, draw ``a^1..a^N ~ pi(. | s)`` (one batched ``policy.sample(td, N)`` call,
``[N, *B, H, A]``), score the executed part of each chunk with a learned ``Q(s, a_{:h})`` and execute

.. math::

    a^\\star = a^{i^\\star}, \\qquad i^\\star = \\arg\\max_{i \\le N} Q(s, \\operatorname{flat}(a^i_{:h}))

(the IDQL / PostBC Best-of-N policy; the paper uses an IQL critic, N = 4-32). ``N = 1`` is the base
policy itself: the same sample for the same RNG state, whatever the critic says. The critic is trained
separately (:func:`postbc.train.finetune_best_of_n.finetune_best_of_n`, IQL expectile objective); the
policy is never updated.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from postbc.modules import DiffusionPolicy
    >>> policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1)
    >>> q = TensorDictModule(lambda o, a: -a.norm(dim=-1, keepdim=True), in_keys=["observation", "action"],
    ...                      out_keys=["state_action_value"])
    >>> actor = BestOfNActor(policy, q, num_samples=8, action_steps=2)
    >>> td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
    >>> td["action"].shape, td["action_chunk"].shape, td["bon_q"].shape
    (torch.Size([5, 4]), torch.Size([5, 4, 2]), torch.Size([5, 1]))
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from postbc import keys
from postbc.data.chunks import flatten_chunk
from postbc.modules.dppo import ACTION_CHUNK, ChunkPolicy

BON_Q = "bon_q"


class BestOfNActor(TensorDictModuleBase):
    """Execute the best of ``num_samples`` policy chunks under a critic ``Q(s, flat executed chunk)``.

    Args:
        policy: a GBC policy with ``sample(td, N) -> [N, *B, H, A]`` (env units) and ``horizon``.
        qvalue: a TensorDict module reading ``observation_key`` ``[*S, D]`` and ``action_key`` ``[*S, h*A]``
            and writing ``qvalue_key`` ``[*S, 1]`` (the critic the IQL loss trains).
        num_samples: N (>= 1; mutable attribute, e.g. 1 to collect with the base policy).
        action_steps: ``h``, executed actions per chunk (default ``H``); Q sees those ``h`` actions.
        observation_key, action_key, chunk_key, q_key, qvalue_key: tensordict keys.

    Keys read: "observation" ``[*B, D]``.
    Keys written: "action" ``[*B, h*A]`` (flat executed chunk, env units, for
    :class:`~postbc.transforms.ExecuteChunk`), "action_chunk" ``[*B, H, A]`` (the chosen chunk),
    "bon_q" ``[*B, 1]`` (its Q value).
    """

    def __init__(
        self,
        policy,
        qvalue,
        num_samples: int,
        *,
        action_steps: int | None = None,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        chunk_key: NestedKey = ACTION_CHUNK,
        q_key: NestedKey = BON_Q,
        qvalue_key: NestedKey = "state_action_value",
    ) -> None:
        super().__init__()
        if not hasattr(policy, "sample"):
            raise TypeError(f"BestOfNActor needs a policy with sample(td, num_samples); got {type(policy).__name__}")
        horizon = int(policy.horizon)
        action_steps = horizon if action_steps is None else int(action_steps)
        if not 1 <= action_steps <= horizon:
            raise ValueError(f"action_steps must be in [1, horizon={horizon}], got {action_steps}")
        self.policy, self.qvalue = policy, qvalue
        self.num_samples = num_samples
        self.action_steps = action_steps
        self.observation_key, self.action_key, self.chunk_key = observation_key, action_key, chunk_key
        self.q_key, self.qvalue_key = q_key, qvalue_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key, chunk_key, q_key]

    @property
    def num_samples(self) -> int:
        return self._num_samples

    @num_samples.setter
    def num_samples(self, value: int) -> None:
        if int(value) < 1:
            raise ValueError(f"num_samples must be >= 1, got {value}")
        self._num_samples = int(value)

    def score(self, observation: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """``Q(s, flat(a_{:h}))`` of candidate chunks ``[N, *B, H, A]`` for observations ``[*B, D]`` -> ``[N, *B]``."""
        n, batch = chunks.shape[0], chunks.shape[1:-2]
        td = TensorDict(
            {
                self.observation_key: observation.expand(n, *observation.shape),  # (N, *B, D)
                self.action_key: flatten_chunk(chunks[..., : self.action_steps, :]),  # (N, *B, h*A)
            },
            batch_size=[n, *batch],
        )
        q = self.qvalue(td).get(self.qvalue_key)
        if q.shape != (n, *batch, 1):
            raise ValueError(
                f"BestOfNActor: qvalue wrote {self.qvalue_key!r} with shape {tuple(q.shape)}, expected {(n, *batch, 1)}"
            )
        return q.squeeze(-1)  # (N, *B)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.observation_key not in tensordict.keys(include_nested=True):
            raise KeyError(f"BestOfNActor: the input has no {self.observation_key!r} entry")
        observation = tensordict.get(self.observation_key)
        chunks = self.policy.sample(tensordict, self.num_samples)  # (N, *B, H, A)
        q = self.score(observation, chunks)  # (N, *B)
        best = q.argmax(0)  # (*B,)
        index = best.reshape(1, *best.shape, 1, 1).expand(1, *chunks.shape[1:])  # (1, *B, H, A)
        chosen = chunks.gather(0, index).squeeze(0)  # (*B, H, A)
        tensordict.set(self.chunk_key, chosen)
        tensordict.set(self.q_key, q.gather(0, best.unsqueeze(0)).squeeze(0).unsqueeze(-1))  # (*B, 1)
        tensordict.set(self.action_key, flatten_chunk(chosen[..., : self.action_steps, :]))  # (*B, h*A)
        return tensordict

    def chunk_policy(self) -> ChunkPolicy:
        """A module writing the chosen env-unit chunk ``[*B, H, A]`` as "action" (for ``postbc.evaluate``)."""
        return ChunkPolicy(self, deterministic=False, action_key=self.action_key, chunk_key=self.chunk_key)

    def extra_repr(self) -> str:
        return f"num_samples={self.num_samples}, action_steps={self.action_steps}"
