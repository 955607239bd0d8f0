"""ChunkQueueActor: one action per step from a policy's chunk, on unbatched envs as on batched ones."""

import torch
from torchrl.envs import GymEnv, InitTracker, SerialEnv, TransformedEnv, check_env_specs

from postbc.modules import ChunkQueueActor, DiffusionPolicy

H, REPLAN = 4, 2


def _policy():
    torch.manual_seed(0)
    return DiffusionPolicy(3, 1, horizon=H, width=16, num_blocks=1, num_inference_steps=2)


def _rollout(env, policy, steps=20):
    env.set_seed(0)
    torch.manual_seed(1)
    actor = ChunkQueueActor(policy, n_steps=H, replan_interval=REPLAN, action_keys=["action"])
    return env.rollout(steps, actor, break_when_any_done=False)


def test_an_unbatched_env_gets_the_actions_of_a_batch_of_one():
    policy = _policy()
    single = _rollout(TransformedEnv(GymEnv("Pendulum-v1"), InitTracker()), policy)
    batched = _rollout(TransformedEnv(SerialEnv(1, lambda: GymEnv("Pendulum-v1")), InitTracker()), policy)
    assert single["action"].shape == (20, 1)  # [T, A], what the env's action_spec says
    assert torch.equal(single["action"], batched["action"][0])
    assert torch.equal(single["next", "observation"], batched["next", "observation"][0])


def test_the_queue_serves_the_chunk_in_order_and_replans_every_interval():
    env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    check_env_specs(env)
    out = _rollout(env, _policy())
    chunks = out["action_orig"]  # (T, H, A) the queued chunk at every step
    for t in range(out.shape[0]):
        assert torch.equal(out["action"][t], chunks[t][t % REPLAN]), t  # the (t mod h)-th action of its chunk
        assert env.action_spec.is_in(out["action"][t])
        if t % REPLAN:  # between replans the chunk stays; at a replan it is a new sample
            assert torch.equal(chunks[t], chunks[t - 1]), t
        elif t:
            assert not torch.equal(chunks[t], chunks[t - 1]), t


def test_a_first_call_without_is_init_starts_a_chunk_instead_of_raising():
    import torch
    from torchrl.envs import GymEnv, InitTracker

    from postbc.modules import ChunkQueueActor, DiffusionPolicy

    env = GymEnv("Pendulum-v1").append_transform(InitTracker())
    policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
    actor = ChunkQueueActor(policy, n_steps=4, replan_interval=1, action_keys=["action"])
    probe = env.fake_tensordict()  # is_init False and no queued chunk: TorchRL's wrapper raises here
    assert not bool(probe["is_init"].any())
    torch.manual_seed(0)
    first = policy(probe.clone())["action"][0]  # the first action of the chunk the policy samples
    torch.manual_seed(0)
    assert torch.equal(actor(probe)["action"], first)


# ------------------------------------------------------------------ as_actor: the one adapter for a base env
def test_as_actor_queues_like_the_wrapper_and_recedes_one_action_at_a_time():
    from postbc.modules import FirstActionActor, as_actor

    env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    policy = _policy()
    queue = as_actor(policy, REPLAN, env=env)
    assert isinstance(queue, ChunkQueueActor) and (queue.n_steps, queue.replan_interval) == (H, REPLAN)
    env.set_seed(0)
    torch.manual_seed(1)
    queued = env.rollout(20, queue, break_when_any_done=False)
    torch.testing.assert_close(queued["action"], _rollout(env, policy)["action"])

    receding = as_actor(policy, mode="receding")
    assert isinstance(receding, FirstActionActor)
    bare = GymEnv("Pendulum-v1")  # stateless: no InitTracker needed
    out = bare.rollout(5, receding)
    assert out["action"].shape == (5, 1) and torch.equal(out["action"], out["action_chunk"][:, 0])
    env.set_seed(0)
    torch.manual_seed(1)
    one = env.rollout(5, as_actor(policy, 1), break_when_any_done=False)
    env.set_seed(0)
    torch.manual_seed(1)
    torch.testing.assert_close(env.rollout(5, receding, break_when_any_done=False)["action"], one["action"])

    batched = TransformedEnv(SerialEnv(2, lambda: GymEnv("Pendulum-v1")), InitTracker())
    assert batched.rollout(4, as_actor(policy, REPLAN, env=batched))["action"].shape == (2, 4, 1)


def test_as_actor_errors_name_the_fix():
    import pytest

    from postbc.modules import as_actor
    from postbc.modules.dppo import DiffusionChainActor
    from postbc.transforms import ExecuteChunk

    policy = _policy()
    with pytest.raises(ValueError, match="mode"):
        as_actor(policy, mode="ensemble")
    with pytest.raises(ValueError, match=r"action_steps must be in \[1, H=4\]"):
        as_actor(policy, 0)
    with pytest.raises(ValueError, match="receding"):
        as_actor(policy, 2, mode="receding")
    with pytest.raises(ValueError, match="InitTracker"):
        as_actor(policy, 2, env=GymEnv("Pendulum-v1"))
    as_actor(policy, env=GymEnv("Pendulum-v1"), mode="receding")  # the stateless mode needs none
    with pytest.raises(ValueError, match=r"ChunkActor\(policy, 2\)"):
        as_actor(policy, 2, env=TransformedEnv(GymEnv("Pendulum-v1"), ExecuteChunk(2)).append_transform(InitTracker()))
    chain = DiffusionChainActor(policy, finetune_steps=1)
    with pytest.raises(TypeError, match="chunk_policy"):
        as_actor(chain)
    assert as_actor(chain.chunk_policy(), 2).n_steps == H  # the chunk view: H read through it
    with pytest.raises(TypeError, match="horizon"):
        as_actor(torch.nn.Identity())
