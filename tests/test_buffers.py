"""Chunks are exact at episode boundaries and every transition is a chunk start equally often."""

import pytest
import torch
from tensordict import TensorDict

from postbc.data.buffers import chunk_demos, chunk_transitions, demo_buffer

LENGTHS = [3, 7, 1, 5]  # unequal on purpose, one episode shorter than the chunk


def hand_built_demos():
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(LENGTHS)])
    step = torch.cat([torch.arange(n) for n in LENGTHS])
    # action encodes (episode, step) so any leak across episodes is visible: 100 * episode + step
    action = torch.stack([100.0 * episode + step, -(100.0 * episode + step)], -1)
    obs = torch.stack([10.0 * episode + step, torch.ones_like(step, dtype=torch.float)], -1)
    return TensorDict(
        observation=obs, action=action, episode=episode, step_count=step.unsqueeze(-1), batch_size=[len(step)]
    )


@pytest.mark.parametrize("horizon", [1, 2, 4])
def test_chunks_never_cross_an_episode_and_pads_are_exact(horizon):
    demos = hand_built_demos()
    rows = chunk_demos(demos, horizon)
    assert rows["action"].shape == (sum(LENGTHS), horizon, 2)
    for i in range(rows.shape[0]):
        ep, t = int(demos["episode"][i]), int(demos["step_count"][i, 0])
        n = LENGTHS[ep]
        for k in range(horizon):
            pad = t + k >= n
            assert bool(rows["action_is_pad"][i, k]) == pad
            expected = 100.0 * ep + min(t + k, n - 1)  # pads repeat the episode's last action
            assert rows["action"][i, k, 0].item() == expected


def test_observation_history_is_padded_at_episode_start():
    demos = hand_built_demos()
    rows = chunk_demos(demos, 1, obs_history=3)
    assert rows["observation"].shape == (sum(LENGTHS), 3, 2)
    for i in range(rows.shape[0]):
        ep, t = int(demos["episode"][i]), int(demos["step_count"][i, 0])
        expected = [10.0 * ep + max(t - j, 0) for j in (2, 1, 0)]  # oldest first
        assert rows["observation"][i, :, 0].tolist() == expected


def test_chunk_starts_are_uniform_over_transitions():
    """Pearson chi-square over 16 rows x 32k draws: a sampler that favours short episodes or drops the
    last H-1 starts (SliceSampler) fails by orders of magnitude (chi2 > 1000)."""
    demos = hand_built_demos()
    n = sum(LENGTHS)
    rb = demo_buffer(demos, batch_size=4096, horizon=4, seed=0)
    counts = torch.zeros(n)
    for _ in range(8):
        counts += torch.bincount(rb.sample()["index"], minlength=n)
    expected = counts.sum() / n
    chi2 = ((counts - expected) ** 2 / expected).sum().item()
    # chi-square with 15 dof: the 99.9% quantile is 37.7
    assert chi2 < 37.7, f"chi2={chi2:.1f}, counts={counts.tolist()}"
    assert (counts > 0).all(), (
        "every transition, the last H-1 of each episode included, must be a chunk start"
    )


def test_buffer_sampling_is_reproducible_from_its_seed():
    demos = hand_built_demos()
    a = demo_buffer(demos, batch_size=8, horizon=2, seed=3)
    b = demo_buffer(demos, batch_size=8, horizon=2, seed=3)
    torch.manual_seed(0)
    ia = a.sample()["index"]
    torch.manual_seed(1)
    ib = b.sample()["index"]
    assert torch.equal(ia, ib)


def test_non_contiguous_episodes_are_rejected():
    demos = hand_built_demos()
    demos["episode"][0] = 3
    with pytest.raises(ValueError, match="contiguous"):
        chunk_demos(demos, 2)


def test_missing_episode_column_names_the_key():
    demos = hand_built_demos().exclude("episode")
    with pytest.raises(KeyError, match="episode.*traj_ids.*done"):
        demo_buffer(demos, batch_size=2)


@pytest.mark.parametrize("source", ["done", "traj_ids"])
def test_episodes_come_from_done_flags_or_a_collectors_traj_ids(source):
    """Stock TorchRL data has no "episode" column: the chunks and the ensemble's bootstrap derive it."""
    from postbc.posterior import PosteriorEnsemble

    demos = hand_built_demos()
    episode = demos["episode"]
    stock = demos.exclude("episode")
    if source == "done":
        stock["next", "done"] = torch.cat([episode[1:] != episode[:-1], torch.ones(1, dtype=torch.bool)])[:, None]
    else:
        stock["collector", "traj_ids"] = episode + 7  # any ids, contiguous per trajectory
    for key in ("action", "action_is_pad", "observation"):
        torch.testing.assert_close(chunk_demos(stock, 4)[key], chunk_demos(demos, 4)[key])
    ens = PosteriorEnsemble(2, 2, num_members=3, hidden_sizes=(8,))
    gen = torch.Generator().manual_seed(0)
    rows, lengths = ens._resample(stock, stock.shape[0], "trajectory", gen)
    rows_ref, lengths_ref = ens._resample(demos, demos.shape[0], "trajectory", torch.Generator().manual_seed(0))
    assert torch.equal(rows, rows_ref) and torch.equal(lengths, lengths_ref)  # the same episodes resampled
    ens.fit(stock, steps=2, progress=False)  # and the whole fit runs on stock data


def test_chunk_transitions_match_what_execute_chunk_reports():
    """Step-level Pendulum transitions, chunked, equal the chunk env's own transitions for the same actions."""
    from torchrl.envs import GymEnv, StepCounter, TransformedEnv
    from torchrl.envs.utils import step_mdp

    from postbc.transforms import ExecuteChunk

    h, gamma, steps = 4, 0.9, 10
    actions = torch.rand(steps, 1, generator=torch.Generator().manual_seed(0)) * 4 - 2  # (T, A)
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=steps))
    env.set_seed(3)
    td, rows = env.reset(), []
    for t in range(steps):
        td = env.step(td.set("action", actions[t]))
        rows.append(td.clone())
        td = step_mdp(td)
    trajectory = torch.stack(rows).set("episode", torch.zeros(steps, dtype=torch.int64))
    chunked = chunk_transitions(trajectory, h, gamma=gamma)

    chunk_env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=steps))
    chunk_env.append_transform(ExecuteChunk(h, gamma=gamma))
    chunk_env.set_seed(3)
    padded = torch.cat([actions, actions[-1:].expand(2, 1)])  # (12, A): the last chunk runs 2 of its 4 actions
    td = chunk_env.reset()
    for i, start in enumerate(range(0, steps, h)):
        td = chunk_env.step(td.set("action", padded[start : start + h].flatten()))
        row = chunked[start]
        torch.testing.assert_close(row["observation"], td["observation"])
        torch.testing.assert_close(row["action"], td["action"])
        for key in ("observation", "reward", "done", "truncated", "executed_steps"):
            torch.testing.assert_close(row["next", key], td["next", key], msg=f"chunk {i}: next {key}")
        td = step_mdp(td)
    assert chunked["next", "executed_steps"].flatten().tolist() == [4, 4, 4, 4, 4, 4, 4, 3, 2, 1]


def test_chunk_transitions_errors():
    steps = TensorDict(action=torch.zeros(3, 1), episode=torch.zeros(3, dtype=torch.int64), batch_size=[3])
    with pytest.raises(KeyError, match="reward"):
        chunk_transitions(steps, 2)
    with pytest.raises(ValueError, match="action_steps"):
        chunk_transitions(steps, 0)
