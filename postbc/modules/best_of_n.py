"""Q-ranked Best-of-N: sample N chunks from a frozen GBC policy, execute the one a critic ranks highest.

For an observation ``s``, draw ``a^1..a^N ~ pi(. | s)`` (one batched ``policy.sample(td, N)`` call,
``[N, *B, H, A]``), score the executed part of each chunk with a learned ``Q(s, a_{:h})`` and execute

.. math::

    a^\\star = a^{i^\\star}, \\qquad i^\\star = \\arg\\max_{i \\le N} Q(s, \\operatorname{flat}(a^i_{:h}))

(the IDQL / PostBC Best-of-N policy; the paper uses an IQL critic, N = 4-32). ``N = 1`` is the base
policy itself: the same sample for the same RNG state, whatever the critic says. The critic is trained
separately (TorchRL's :class:`~torchrl.objectives.IQLLoss`, in a loop of one's own or in
:func:`postbc.train.finetune_best_of_n.finetune_best_of_n`); the policy is never updated.

A TorchRL loss trains *its own* parameters: ``IQLLoss(actor, q, v, num_qvalue_nets=K)`` (K = 2 by
default) keeps K freshly drawn copies of ``q``'s parameters (``loss.qvalue_network_params``), and ``q``
is only their template: its weights never change. So the actor takes the loss, ``BestOfNActor(policy,
loss, N)``, and scores with the loss's trained heads (:class:`LossQEnsemble`); given a module that a
live loss holds as such a template, it warns. An argmax over N candidates picks whichever one the
critic overrates most, so the critic should be pessimistic: :class:`LossQEnsemble` ranks by the
minimum over the K heads (or mean - k std), as clipped double Q does for SAC.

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

import gc
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from postbc import keys
from postbc.data.chunks import flatten_chunk
from postbc.modules.dppo import ACTION_CHUNK, ChunkPolicy

BON_Q = "bon_q"
AGGREGATES = ("min", "mean", "mean_std")


def pick_best(candidates: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The candidate with the highest score and that score: ``candidates`` ``[N, *B, *E]``, ``q`` ``[N, *B]``.

    Returns ``(chosen [*B, *E], its score [*B])``.

    >>> pick_best(torch.tensor([[1.0, 2.0], [3.0, 4.0]]), torch.tensor([0.5, 0.9]))
    (tensor([3., 4.]), tensor(0.9000))
    """
    best = q.argmax(0)  # (*B,)
    event = candidates.dim() - q.dim()
    index = best.reshape(1, *best.shape, *([1] * event)).expand(1, *candidates.shape[1:])  # (1, *B, *E)
    return candidates.gather(0, index).squeeze(0), q.gather(0, best.unsqueeze(0)).squeeze(0)


class LossQEnsemble(TensorDictModuleBase):
    """``Q(s, a)`` from a TorchRL loss's own K Q heads, aggregated pessimistically over the heads.

    The loss (``IQLLoss(..., num_qvalue_nets=K)``, ``SACLoss``, ...) keeps its K heads as stacked
    functional parameters (``loss.qvalue_network_params``, ``[K]``), which its optimizer trains; the
    module passed to its constructor is only their template. This module runs the template under those
    parameters with ``torch.vmap`` (read at every call, so a ``loss.load_state_dict`` is seen) and
    writes one value per input row.

    Args:
        loss: a TorchRL loss with ``qvalue_network`` and ``qvalue_network_params``.
        aggregate: ``"min"`` (default: clipped double Q), ``"mean"``, or ``"mean_std"``
            (``mean - std_coef * std`` over the heads; needs K >= 2).
        std_coef: ``k`` of ``"mean_std"``.
        qvalue_key: the key the heads write and this module writes (``"state_action_value"``).

    Keys read: the Q template's in_keys. Keys written: ``qvalue_key`` ``[*B, 1]``.

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from torchrl.objectives import IQLLoss
        >>> q = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[8]), in_keys=["observation", "action"])
        >>> v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[8]), in_keys=["observation"])
        >>> actor = TensorDictModule(torch.nn.Linear(2, 1), in_keys=["observation"], out_keys=["action"])
        >>> loss = IQLLoss(actor, q, v, num_qvalue_nets=2)
        >>> critic = LossQEnsemble(loss)
        >>> td = TensorDict(observation=torch.randn(5, 2), action=torch.randn(5, 1), batch_size=[5])
        >>> critic(td)["state_action_value"].shape, critic.heads(td).shape
        (torch.Size([5, 1]), torch.Size([2, 5, 1]))
    """

    def __init__(self, loss, *, aggregate: str = "min", std_coef: float = 1.0,
                 qvalue_key: NestedKey = "state_action_value") -> None:  # fmt: skip
        super().__init__()
        if aggregate not in AGGREGATES:
            raise ValueError(f"LossQEnsemble: aggregate must be one of {AGGREGATES}, got {aggregate!r}")
        for name in ("qvalue_network", "qvalue_network_params"):
            if not hasattr(loss, name):
                raise TypeError(f"LossQEnsemble needs a loss with {name!r}; {type(loss).__name__} has none")
        num_heads = loss.qvalue_network_params.batch_size
        if aggregate == "mean_std" and (not num_heads or num_heads[0] < 2):
            raise ValueError(f"LossQEnsemble: 'mean_std' needs >= 2 Q heads, the loss has {tuple(num_heads)}")
        # the loss is referenced, not owned: its parameters stay in its state_dict only
        object.__setattr__(self, "loss", loss)
        self.aggregate, self.std_coef, self.qvalue_key = aggregate, float(std_coef), qvalue_key
        self.in_keys = list(loss.qvalue_network.in_keys)
        self.out_keys = [qvalue_key]

    def heads(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Every head's value ``[K, *B, 1]`` (``K = 1`` for a loss with a single, unstacked head)."""
        network, params = self.loss.qvalue_network, self.loss.qvalue_network_params
        inputs = tensordict.select(*self.in_keys)
        if params.batch_dims == 0:
            params = params.unsqueeze(0)

        def one_head(p, td):
            with p.to_module(network):
                return network(td).get(self.qvalue_key)

        return torch.vmap(one_head, (0, None), randomness="same")(params, inputs)  # (K, *B, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = self.heads(tensordict)  # (K, *B, 1)
        if self.aggregate == "min":
            value = q.min(0).values
        elif self.aggregate == "mean":
            value = q.mean(0)
        else:
            value = q.mean(0) - self.std_coef * q.std(0)
        return tensordict.set(self.qvalue_key, value)  # (*B, 1)

    def extra_repr(self) -> str:
        return f"aggregate={self.aggregate!r}, heads={tuple(self.loss.qvalue_network_params.batch_size)}"


def template_of_a_loss(module) -> str | None:
    """The attribute (e.g. ``"qvalue_network"``) under which a live TorchRL loss holds ``module`` as the
    template of parameters it trains elsewhere, or ``None``.

    A TorchRL loss keeps a module it converts to functional form in its ``__dict__`` and trains the
    parameters ``loss.<name>_params``: the module's own when they are shared (``IQLLoss(...,
    num_qvalue_nets=1)``), freshly drawn copies otherwise (K >= 2 heads). A module whose parameters are
    copies, and equal none of the loss's heads (none was loaded back into it), is such a template.
    Found among the objects referring to ``module`` (one scan of the garbage collector's objects).
    """
    own = dict(module.named_parameters())
    if not own:
        return None
    own_ids = {id(p) for p in own.values()}
    for ref in gc.get_referrers(module):
        if not isinstance(ref, dict) or "_has_update_associated" not in ref:  # a LossModule's __dict__
            continue
        for name, value in list(ref.items()):
            params = (ref.get("_modules") or {}).get(f"{name}_params") if value is module else None
            if params is None:
                continue
            if own_ids <= {id(p) for p in params.values(True, True)}:
                continue  # the loss trains the module's own parameters
            heads = params.unsqueeze(0) if params.batch_dims == 0 else params
            current = TensorDict.from_module(module)
            if not any(_same_weights(current, head) for head in heads.unbind(0)):
                return name
    return None


def _same_weights(current: TensorDictBase, head: TensorDictBase) -> bool:
    names = [k for k in current.keys(True, True) if k in head.keys(True, True)]
    return bool(names) and all(torch.equal(current.get(k), head.get(k)) for k in names)


class BestOfNActor(TensorDictModuleBase):
    """Execute the best of ``num_samples`` policy chunks under a critic ``Q(s, flat executed chunk)``.

    Args:
        policy: a GBC policy with ``sample(td, N) -> [N, *B, H, A]`` (env units) and ``horizon``.
        qvalue: the critic. A TorchRL loss with Q heads (``IQLLoss``, ``SACLoss``, ...): the actor ranks
            with the parameters the loss trains, ``LossQEnsemble(loss)`` (the minimum over its heads). Or a
            TensorDict module reading ``critic_observation_key`` ``[*S, D]`` and ``action_key`` ``[*S, h*A]``
            and writing ``qvalue_key`` ``[*S, 1]`` whose own weights are the trained ones (a
            :class:`LossQEnsemble`, the module of an ``IQLLoss(..., num_qvalue_nets=1)``, which trains its
            parameters, a known ``Q``). A module that a live loss holds only as the template of its heads
            (``q`` of ``IQLLoss(actor, q, v)``, whose weights the loss never changes) gets a
            ``UserWarning``, when the actor is built or at its first call.
        num_samples: N (>= 1; mutable attribute, e.g. 1 to collect with the base policy).
        action_steps: ``h``, executed actions per chunk (default ``H``); Q sees those ``h`` actions.
        critic_observation_key: the observation key the critic reads (default ``observation_key``; e.g. a
            normalized copy written by an env transform).
        observation_key: the observation the policy reads (default "observation").
        action_key: where the flat executed chunk is written (default "action"); the critic reads its
            candidates under the same key.
        chunk_key: where the chosen chunk ``[*B, H, A]`` is written (default "action_chunk").
        q_key: where the chosen chunk's Q value is written (default "bon_q").
        qvalue_key: the key the critic writes its value under (default "state_action_value").

    Keys read: "observation" ``[*B, D]`` (and ``critic_observation_key``).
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
        critic_observation_key: NestedKey | None = None,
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
        if isinstance(qvalue, LossModule):
            qvalue = LossQEnsemble(qvalue, qvalue_key=qvalue_key)
        self.policy, self.qvalue = policy, qvalue
        self._template_checked = self._warn_if_template()
        self.num_samples = num_samples
        self.action_steps = action_steps
        self.observation_key, self.action_key, self.chunk_key = observation_key, action_key, chunk_key
        self.critic_observation_key = observation_key if critic_observation_key is None else critic_observation_key
        self.q_key, self.qvalue_key = q_key, qvalue_key
        self.in_keys = list(dict.fromkeys([observation_key, self.critic_observation_key]))
        self.out_keys = [action_key, chunk_key, q_key]

    def _warn_if_template(self, stacklevel: int = 3) -> bool:
        """Warn if ``qvalue`` is a live loss's untrained template; True once a loss holding it was seen."""
        if isinstance(self.qvalue, LossQEnsemble) or not isinstance(self.qvalue, torch.nn.Module):
            return True
        name = template_of_a_loss(self.qvalue)
        if name is not None:
            warnings.warn(
                f"BestOfNActor: this {type(self.qvalue).__name__} is the template of a TorchRL loss's {name!r}: the "
                f"loss trains its own copies of its parameters (loss.{name}_params), never these weights, so the "
                "actor would rank with an untrained critic. Pass the loss, BestOfNActor(policy, loss, N) (its "
                "trained heads, through LossQEnsemble), or build the loss with num_qvalue_nets=1 (it then trains "
                "the module's own parameters)",
                UserWarning,
                stacklevel=stacklevel,
            )
            return True
        return False

    @property
    def num_samples(self) -> int:
        return self._num_samples

    @num_samples.setter
    def num_samples(self, value: int) -> None:
        if int(value) < 1:
            raise ValueError(f"num_samples must be >= 1, got {value}")
        self._num_samples = int(value)

    def score(self, observation: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """``Q(s, flat(a_{:h}))`` of chunks ``[N, *B, H, A]`` for critic observations ``[*B, D]`` -> ``[N, *B]``."""
        n, batch = chunks.shape[0], chunks.shape[1:-2]
        td = TensorDict(
            {
                self.critic_observation_key: observation.expand(n, *observation.shape),  # (N, *B, D)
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
        for key in self.in_keys:
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(f"BestOfNActor: the input has no {key!r} entry")
        if not self._template_checked:  # a loss built after the actor: look once more, at the first call
            self._warn_if_template(stacklevel=6)  # the line that called the actor
            self._template_checked = True
        chunks = self.policy.sample(tensordict, self.num_samples)  # (N, *B, H, A)
        q = self.score(tensordict.get(self.critic_observation_key), chunks)  # (N, *B)
        chosen, best_q = pick_best(chunks, q)  # (*B, H, A), (*B,)
        tensordict.set(self.chunk_key, chosen)
        tensordict.set(self.q_key, best_q.unsqueeze(-1))  # (*B, 1)
        tensordict.set(self.action_key, flatten_chunk(chosen[..., : self.action_steps, :]))  # (*B, h*A)
        return tensordict

    def chunk_policy(self) -> ChunkPolicy:
        """A module writing the chosen env-unit chunk ``[*B, H, A]`` as "action" (for ``postbc.evaluate``)."""
        return ChunkPolicy(self, deterministic=False, action_key=self.action_key, chunk_key=self.chunk_key)

    def extra_repr(self) -> str:
        return f"num_samples={self.num_samples}, action_steps={self.action_steps}"


class RankedNoiseActor(TensorDictModuleBase):
    """A DSRL noise actor deployed as Best-of-N over its own draws: the mode and ``N - 1`` samples, ranked.

    For an observation ``s`` the candidates are the actor's deterministic noise ``w^1`` (what the
    actor plays in evaluation) and ``w^2..w^N ~ pi_W(. | s)``; ``score(tensordict, w)`` ``[N, *B]``
    ranks them and the best is written as the action, for the env's
    :class:`~postbc.transforms.noise_to_action.NoiseToAction` to decode. With DSRL-NA,
    ``score = loss.noise_value`` (:meth:`postbc.losses.dsrl_na.DSRLNALoss.noise_value`: each noise decoded
    and scored by ``min_j Q^A_j``). ``N = 1`` is the deterministic actor itself. The actor and the
    critics are not changed; no env step is spent. An actor without a distribution (e.g.
    :class:`~postbc.train.dsrl_policies.GaussianNoisePolicy`, the pretrained policy's own noise) is
    called N times: then every candidate is a draw, which ranks the base policy's samples (Best-of-N).

    Args:
        actor: a TorchRL ``ProbabilisticActor`` over the noise (e.g. :func:`postbc.losses.dsrl.make_noise_actor`),
            or any module that writes a sampled noise under ``action_key``.
        score: callable ``(tensordict, noise [N, *B, D]) -> [N, *B]``.
        num_samples: N (>= 1), the mode included.
        action_key: where the chosen noise ``[*B, D]`` is written (default "action").
        q_key: where its score ``[*B, 1]`` is written (default "bon_q").

    Keys read: the actor's in_keys (and whatever ``score`` reads). Keys written: ``action_key``, ``q_key``.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from postbc.envs.bandit import ContextualBandit
        >>> from postbc.losses.dsrl import make_dsrl_na
        >>> from postbc.modules.diffusion import DiffusionPolicy
        >>> from postbc.transforms import ExecuteChunk
        >>> from postbc.transforms.noise_to_action import NoiseToAction
        >>> env = TransformedEnv(ContextualBandit(), ExecuteChunk(1))
        >>> _ = env.append_transform(NoiseToAction(DiffusionPolicy(2, 2, width=16, num_blocks=1)))
        >>> actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1)
        >>> ranked = RankedNoiseActor(actor, loss.noise_value, num_samples=8)
        >>> td = ranked(env.reset())
        >>> td["action"].shape, td["bon_q"].shape
        (torch.Size([2]), torch.Size([1]))
    """

    def __init__(self, actor, score, num_samples: int, *, action_key: NestedKey = keys.ACTION,
                 q_key: NestedKey = BON_Q) -> None:  # fmt: skip
        super().__init__()
        if not hasattr(actor, "in_keys"):
            raise TypeError(f"RankedNoiseActor needs a TensorDict module as actor; got {type(actor).__name__}")
        self.actor, self.score = actor, score
        self.num_samples = num_samples
        self.action_key, self.q_key = action_key, q_key
        self.in_keys = list(actor.in_keys)
        self.out_keys = [action_key, q_key]

    num_samples = BestOfNActor.num_samples

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(f"RankedNoiseActor: the input has no {key!r} entry")
        noise = self._candidates(tensordict.select(*self.in_keys))  # (N, *B, D)
        q = self.score(tensordict, noise)  # (N, *B)
        if q.shape != noise.shape[:-1]:
            raise ValueError(
                f"RankedNoiseActor: score returned shape {tuple(q.shape)}, expected {tuple(noise.shape[:-1])}"
            )
        chosen, best_q = pick_best(noise, q)  # (*B, D), (*B,)
        tensordict.set(self.q_key, best_q.unsqueeze(-1))  # (*B, 1)
        return tensordict.set(self.action_key, chosen)

    def _candidates(self, inputs: TensorDictBase) -> torch.Tensor:
        """The mode and ``N - 1`` draws ``[N, *B, D]``: from one evaluation of the actor's distribution, or
        ``N`` calls of a module without one (the first under the deterministic exploration type)."""
        n = self.num_samples
        if hasattr(self.actor, "get_dist"):
            dist = self.actor.get_dist(inputs.copy())
            mode = dist.deterministic_sample  # what the actor plays under DETERMINISTIC
            return torch.cat([mode.unsqueeze(0), dist.sample((n - 1,)).to(mode.dtype)], 0)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            first = self.actor(inputs.copy()).get(self.action_key)
        with set_exploration_type(ExplorationType.RANDOM):
            rest = [self.actor(inputs.copy()).get(self.action_key) for _ in range(n - 1)]
        return torch.stack([first, *rest])

    def extra_repr(self) -> str:
        return f"num_samples={self.num_samples}"
