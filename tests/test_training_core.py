"""Sampler and loss: tuples, goals, negatives, resumable shuffles, the InfoNCE maths."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lmls.data.config import GoalMode
from lmls.data.dataset import EpisodeDataset
from lmls.data.transitions import TransitionIndex, ViewNeighbours, delayed_labels, labelled_frames, split_episodes
from lmls.errors import ConfigError, DatasetError
from lmls.models.dynamics import Dynamics
from lmls.training.config import LossConfig, NegativeMode, SamplerConfig
from lmls.training.losses import lmls_loss
from lmls.training.optim import adam
from lmls.training.sampler import TransitionSampler

from conftest import make_episode, write_dataset


def test_split_is_by_episode_and_reproducible() -> None:
    train, val = split_episodes(10, 0.2, seed=3)
    assert len(val) == 2 and len(train) == 8 and not set(train) & set(val)
    np.testing.assert_array_equal(split_episodes(10, 0.2, seed=3)[1], val)
    assert len(split_episodes(3, 0.01, seed=0)[1]) == 1  # at least one validation episode
    assert len(split_episodes(1, 0.5, seed=0)[1]) == 0


@pytest.mark.parametrize("stride", [1, 3])
def test_index_addresses_frames_and_actions(dataset_root: Path, stride: int) -> None:
    ds = EpisodeDataset(dataset_root, stride=stride)
    index = TransitionIndex(ds, np.array([0, 2]), "translation")
    expected = sum(ds.episode_length(e) - 1 for e in (0, 2))
    assert len(index) == expected
    np.testing.assert_array_equal(index.next_frame - index.frame, stride)
    np.testing.assert_allclose(index.actions, np.concatenate([ds.actions(0), ds.actions(2)]), atol=1e-7)
    rng = np.random.default_rng(0)
    rows = np.arange(len(index))
    last = index.goal_frames(rows, GoalMode.LAST, rng)
    later = index.goal_frames(rows, GoalMode.LATER, rng)
    for row in rows:
        episode = index.episode[row]
        end = ds.reader.from_index[episode] + ds.raw_frame(int(episode), -1)
        assert last[row] == end
        assert index.frame[row] < later[row] <= end
        assert (later[row] - ds.reader.from_index[episode]) % stride == 0


@pytest.mark.parametrize("stride", [1, 2])
def test_later_closed_goals_are_later_frames_with_the_gripper_closed(dataset_root: Path, stride: int) -> None:
    ds = EpisodeDataset(dataset_root, stride=stride)
    index = TransitionIndex(ds, np.arange(3), "translation")
    rows = np.arange(len(index))
    rng = np.random.default_rng(0)
    drawn = np.stack([index.goal_frames(rows, GoalMode.LATER_CLOSED, rng) for _ in range(20)])
    for row in rows:
        episode = int(index.episode[row])
        start = ds.reader.from_index[episode]
        labels = ds.gripper_labels(episode)
        positions = (drawn[:, row] - start) // stride
        assert (labels[positions] == 1).all() and (drawn[:, row] > index.frame[row]).all()
        later_closed = np.flatnonzero(labels == 1)
        later_closed = later_closed[later_closed >= index.goal_first[row]]
        assert set(positions) <= set(later_closed)
    assert len(np.unique(drawn[:, 0])) > 1  # random, not always the last frame
    open_throughout = [make_episode(8, seed=k) for k in range(2)]
    for episode in open_throughout:
        episode.gripper_labels[:] = 0
    root = write_dataset(dataset_root.parent / "open", open_throughout)
    never = TransitionIndex(EpisodeDataset(root), np.arange(2), "translation")
    np.testing.assert_array_equal(
        never.goal_frames(np.arange(len(never)), GoalMode.LATER_CLOSED, rng),
        never.goal_frames(np.arange(len(never)), GoalMode.LAST, rng),
    )  # no closed frame: the episode's last


def test_sampler_resumes_with_the_same_batches(dataset_root: Path) -> None:
    ds = EpisodeDataset(dataset_root)
    index = TransitionIndex(ds, np.arange(3), "translation")
    config = SamplerConfig(negatives=5)
    sampler = TransitionSampler(index, config, GoalMode.LATER, batch_size=4, seed=7)
    for _ in range(5):
        sampler.next_batch()
    state = sampler.state_dict()
    expected = [sampler.next_batch() for _ in range(12)]  # crosses an epoch boundary
    resumed = TransitionSampler(index, config, GoalMode.LATER, batch_size=4, seed=7)
    resumed.load_state_dict(state)
    for a, b in zip(expected, [resumed.next_batch() for _ in range(12)], strict=True):
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.goal_frames, b.goal_frames)
        np.testing.assert_array_equal(a.negatives, b.negatives)
    assert a.negatives.shape == (len(a.frames), 5, 3)


def test_an_epoch_visits_every_transition_once(dataset_root: Path) -> None:
    index = TransitionIndex(EpisodeDataset(dataset_root), np.arange(3), "matrix")
    sampler = TransitionSampler(index, SamplerConfig(negatives=2), GoalMode.LAST, batch_size=8, seed=0)
    frames = np.concatenate([b.frames for b in sampler.epoch_batches()])
    np.testing.assert_array_equal(np.sort(frames), np.sort(index.frame))
    assert sampler.batches_per_epoch == int(np.ceil(len(index) / 8))
    second = np.concatenate([b.frames for b in sampler.epoch_batches()])
    assert sampler.epoch == 1 and len(second) == len(index) and not np.array_equal(frames, second)


def test_pool_mode_labels_the_nearest_pool_action(dataset_root: Path) -> None:
    index = TransitionIndex(EpisodeDataset(dataset_root), np.arange(3), "translation")
    sampler = TransitionSampler(
        index, SamplerConfig(negatives=10, negative_mode=NegativeMode.POOL), GoalMode.LAST, 6, seed=1
    )
    batch = sampler.next_batch()
    assert batch.negatives is None and sampler.pool.shape == (10, 3)
    for action, label in zip(batch.actions, batch.pool_labels, strict=True):
        distances = np.linalg.norm(sampler.pool - action, axis=1)
        assert distances[label] == distances.min()


def test_episode_negatives_come_from_the_samples_own_episode(dataset_root: Path) -> None:
    index = TransitionIndex(EpisodeDataset(dataset_root), np.arange(3), "translation")
    plain = TransitionSampler(index, SamplerConfig(negatives=6), GoalMode.LATER, 8, seed=2)
    hard = TransitionSampler(index, SamplerConfig(negatives=6, episode_negatives=4), GoalMode.LATER, 8, seed=2)
    a, b = plain.next_batch(), hard.next_batch()
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.negatives[:, 4:], b.negatives[:, 4:])  # drawn before the episode's share
    assert not np.array_equal(a.negatives[:, :4], b.negatives[:, :4])
    for _ in range(2 * plain.batches_per_epoch):  # every row, over epochs
        b = hard.next_batch()
        rows = np.searchsorted(index.frame, b.frames)
        for row, negatives in zip(rows, b.negatives[:, :4], strict=True):
            own = index.actions[index.episode == index.episode[row]]
            assert all((np.abs(own - n).max(1) == 0).any() for n in negatives)
    with pytest.raises(ConfigError, match="episode_negatives"):
        SamplerConfig(negatives=4, episode_negatives=5)
    with pytest.raises(ConfigError, match="per-sample"):
        SamplerConfig(negatives=8, episode_negatives=2, shared_negatives=True)


@pytest.mark.parametrize("stride", [1, 2])
def test_view_neighbours_are_the_nearest_frames_of_other_episodes_in_the_other_gripper_state(
    dataset_root: Path, stride: int
) -> None:
    ds = EpisodeDataset(dataset_root, stride=stride)
    neighbours = ViewNeighbours(ds, np.arange(3), 3, block=5)  # blocks smaller than the frames
    centre, label, owner = [], [], []
    for e in range(3):
        centre.append(ds.camera_poses(e)[:, :3, 3])
        label.append(ds.gripper_labels(e))
        owner.append(np.full(ds.episode_length(e), e))
    centre, label, owner = np.concatenate(centre), np.concatenate(label), np.concatenate(owner)
    assert len(neighbours.frames) == len(centre) and (np.diff(neighbours.frames) > 0).all()
    for row, found in enumerate(neighbours.table):
        allowed = np.flatnonzero((owner != owner[row]) & (label != label[row]))
        distance = np.linalg.norm(centre[allowed] - centre[row], axis=1)
        expected = neighbours.frames[allowed[np.argsort(distance, kind="stable")[:3]]]
        np.testing.assert_array_equal(found, expected)
    rows = np.searchsorted(neighbours.frames, neighbours.table[neighbours.table >= 0])
    assert (label[rows] != np.repeat(label, 3)).all()  # never the goal's own gripper state

    index = TransitionIndex(ds, np.arange(3), "translation")
    config = SamplerConfig(negatives=6, view_negatives=2)
    sampler = TransitionSampler(index, config, GoalMode.LATER, 8, seed=2, views=neighbours)
    plain = TransitionSampler(index, SamplerConfig(negatives=6), GoalMode.LATER, 8, seed=2)
    batch, reference = sampler.next_batch(), plain.next_batch()
    np.testing.assert_array_equal(batch.goal_frames, reference.goal_frames)  # drawn after the goals
    np.testing.assert_array_equal(batch.negatives, reference.negatives)
    for _ in range(2 * sampler.batches_per_epoch):
        batch = sampler.next_batch()
        assert batch.view_negatives.shape == (len(batch.frames), 2)
        goal_rows = np.searchsorted(neighbours.frames, batch.goal_frames)
        for drawn, row in zip(batch.view_negatives, goal_rows, strict=True):
            assert set(drawn) <= set(neighbours.table[row])
    with pytest.raises(ConfigError, match="ViewNeighbours"):
        TransitionSampler(index, config, GoalMode.LATER, 8, seed=2)
    with pytest.raises(ConfigError, match="pool"):
        SamplerConfig(negatives=6, view_negatives=2, negative_mode=NegativeMode.POOL)


def test_view_neighbours_need_both_gripper_states(tmp_path: Path) -> None:
    episodes = [make_episode(10, seed=k) for k in range(2)]
    for episode in episodes:
        episode.gripper_labels[:] = 1  # a task the expert does with the gripper closed throughout
    ds = EpisodeDataset(write_dataset(tmp_path / "closed", episodes))
    with pytest.raises(DatasetError, match="open and closed"):
        ViewNeighbours(ds, np.arange(2), 4)


def test_a_goal_without_view_neighbours_draws_none(dataset_root: Path) -> None:
    ds = EpisodeDataset(dataset_root)
    neighbours = ViewNeighbours(ds, np.arange(3), 2)
    neighbours.table[0] = -1  # as for an unlabelled goal frame
    neighbours.table[1, 1] = -1  # one neighbour only
    drawn = neighbours.draw(neighbours.frames[[0, 1, 2]], 50, np.random.default_rng(0))
    assert (drawn[0] == -1).all()
    assert (drawn[1] == neighbours.table[1, 0]).all()
    assert set(drawn[2]) == set(neighbours.table[2])
    with pytest.raises(DatasetError, match="not one of"):
        neighbours.draw(np.array([neighbours.frames[-1] + 1]), 1, np.random.default_rng(0))


def test_delayed_gripper_labels_move_every_change_later() -> None:
    labels = np.array([-1, 0, 0, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(delayed_labels(labels, 0), labels)
    np.testing.assert_array_equal(delayed_labels(labels, 2), [-1, -1, -1, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(delayed_labels(labels, 20), np.full(8, -1))
    assert len(delayed_labels(np.zeros(0, np.int64), 3)) == 0


@pytest.mark.parametrize("stride", [1, 2])
def test_labelled_frames_with_a_delay_close_later_on_the_same_frames(dataset_root: Path, stride: int) -> None:
    ds = EpisodeDataset(dataset_root, stride=stride)
    frames, labels = labelled_frames(ds, np.arange(3), None, seed=0)
    late_frames, late = labelled_frames(ds, np.arange(3), None, seed=0, delay=3)
    np.testing.assert_array_equal(frames, late_frames)
    for episode in range(3):
        start = ds.reader.from_index[episode]
        mine = (frames >= start) & (frames < start + ds.reader.lengths[episode])
        switch = ds.reader.lengths[episode] // 2  # the stored frame where the synthetic episodes' label closes
        first_closed = frames[mine][labels[mine] == 1][0] - start
        first_late = late_frames[mine][late[mine] == 1][0] - start
        assert first_closed == switch + (-switch) % stride  # the first kept frame from the switch on
        assert first_late == switch + 3 + (-(switch + 3)) % stride  # ... and from 3 stored frames later
    assert late.sum() < labels.sum()
    with pytest.raises(ConfigError, match="gripper_delay"):
        from lmls.training.config import RunConfig

        RunConfig(dataset=dataset_root, gripper_delay=-1)


def test_one_frame_episodes_cannot_be_trained_on(dataset_root: Path) -> None:
    with pytest.raises(DatasetError, match="no episode has two frames"):
        TransitionIndex(EpisodeDataset(dataset_root, stride=50), np.arange(3), "translation")


def unit(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, dim=-1)


def test_loss_matches_the_written_formula() -> None:
    torch.manual_seed(0)
    dynamics = Dynamics(embedding_dim=8, action_dim=3, hidden_dim=16)
    z_t, z_next, z_goal = unit(torch.randn(4, 8)), unit(torch.randn(4, 8)), unit(torch.randn(4, 8))
    actions, negatives = torch.randn(4, 3), torch.randn(4, 6, 3)
    config = LossConfig(temperature=0.5, distance_weight=2.0, dynamics_weight=3.0)
    loss, parts = lmls_loss(dynamics, z_t, actions, z_next, z_goal, config, negatives=negatives)
    positive = dynamics(z_t, actions)
    logits = [
        torch.stack(
            [positive[b] @ z_goal[b]]
            + [dynamics(z_t[b : b + 1], negatives[b, j : j + 1])[0] @ z_goal[b] for j in range(6)]
        )
        for b in range(4)
    ]
    logits = torch.stack(logits) / 0.5
    expected_d = F.cross_entropy(logits, torch.zeros(4, dtype=torch.long))
    expected_f = ((positive - z_next) ** 2).mean()
    torch.testing.assert_close(loss, 2.0 * expected_d + 3.0 * expected_f)
    assert parts["loss_distance"] == pytest.approx(expected_d.item(), rel=1e-5)
    assert parts["loss_dynamics"] == pytest.approx(expected_f.item(), rel=1e-5)
    loss.backward()
    assert dynamics.action_in.weight.grad is not None


def test_view_negatives_join_the_softmax_after_the_positive_and_absent_ones_are_left_out() -> None:
    torch.manual_seed(2)
    dynamics = Dynamics(embedding_dim=8, action_dim=3, hidden_dim=16)
    z_t, z_next, z_goal = unit(torch.randn(4, 8)), unit(torch.randn(4, 8)), unit(torch.randn(4, 8))
    actions, negatives = torch.randn(4, 3), torch.randn(4, 5, 3)
    views = unit(torch.randn(4, 3, 8)).requires_grad_()
    present = torch.ones(4, 3, dtype=torch.bool)
    present[1, 2] = present[3, 0] = False
    config = LossConfig(temperature=0.2, dynamics_weight=0.0)
    loss, parts = lmls_loss(dynamics, z_t, actions, z_next, z_goal, config, negatives=negatives, views=views,
                            view_present=present)  # fmt: skip
    positive = dynamics(z_t, actions)
    expected = []
    for b in range(4):
        logits = [positive[b] @ z_goal[b]] + [views[b, k] @ z_goal[b] for k in range(3) if present[b, k]]
        logits += [dynamics(z_t[b : b + 1], negatives[b, j : j + 1])[0] @ z_goal[b] for j in range(5)]
        expected.append(F.cross_entropy(torch.stack(logits)[None] / 0.2, torch.zeros(1, dtype=torch.long)))
    torch.testing.assert_close(loss, torch.stack(expected).mean())
    assert parts["view_cos"] == pytest.approx((views * z_goal[:, None]).sum(-1)[present].mean().item(), rel=1e-5)
    loss.backward()
    assert views.grad[1, 2].abs().max() == 0 and views.grad[0, 0].abs().max() > 0  # a left-out one learns nothing
    plain, _ = lmls_loss(dynamics, z_t, actions, z_next, z_goal, config, negatives=negatives)
    assert loss.item() > plain.item()  # more negatives, a harder softmax
    with pytest.raises(ValueError, match="dataset negatives"):
        lmls_loss(dynamics, z_t, actions, z_next, z_goal, config, pool=torch.randn(6, 3),
                  pool_labels=torch.zeros(4, dtype=torch.long), views=views)  # fmt: skip


def test_shared_and_chunked_negatives_give_the_same_loss_and_gradients() -> None:
    torch.manual_seed(1)
    dynamics = Dynamics(embedding_dim=8, action_dim=3, hidden_dim=16)
    z_t, z_next, z_goal = unit(torch.randn(4, 8)), unit(torch.randn(4, 8)), unit(torch.randn(4, 8))
    actions, shared = torch.randn(4, 3), torch.randn(10, 3)
    config = LossConfig(temperature=0.5)

    def loss_and_grad(negatives: torch.Tensor, chunk: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        dynamics.zero_grad()
        loss, _ = lmls_loss(
            dynamics, z_t, actions, z_next, z_goal, LossConfig(temperature=0.5, chunk=chunk), negatives=negatives
        )
        loss.backward()
        return loss.detach(), dynamics.embed_in.weight.grad.clone()

    per_sample, grad = loss_and_grad(shared.expand(4, 10, 3).contiguous(), None)  # the same set for every sample
    for negatives, chunk in ((shared, None), (shared, 3), (shared.expand(4, 10, 3).contiguous(), 4)):
        loss, chunk_grad = loss_and_grad(negatives, chunk)
        torch.testing.assert_close(loss, per_sample)
        torch.testing.assert_close(chunk_grad, grad)
    assert config.chunk is None
    with pytest.raises(Exception, match="chunk must be >= 1"):
        LossConfig(chunk=0)


def test_top1_is_one_when_the_positive_wins_and_pool_mode_works() -> None:
    dynamics = Dynamics(embedding_dim=8, action_dim=3)
    z_t = unit(torch.randn(5, 8))
    actions = torch.randn(5, 3)
    z_goal = dynamics(z_t, actions).detach()  # the true action lands exactly on the goal
    negatives = torch.randn(5, 20, 3) * 10
    _, parts = lmls_loss(dynamics, z_t, actions, z_goal, z_goal, LossConfig(temperature=0.01), negatives=negatives)
    assert parts["top1"] == 1.0 and parts["loss_dynamics"] < 1e-12
    pool = torch.cat([actions, torch.randn(7, 3) * 10])
    _, parts = lmls_loss(
        dynamics, z_t, actions, z_goal, z_goal, LossConfig(temperature=0.01), pool=pool, pool_labels=torch.arange(5)
    )
    assert parts["top1"] == 1.0


def test_the_fused_adam_makes_the_per_tensor_adams_updates() -> None:
    def trained(make: Callable[[list[torch.nn.Parameter]], torch.optim.Optimizer]) -> list[torch.Tensor]:
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(64, 32), torch.nn.ReLU(), torch.nn.Linear(32, 3))
        optimizer = make(list(net.parameters()))
        generator = torch.Generator().manual_seed(1)
        for _ in range(20):
            x, y = torch.randn(16, 64, generator=generator), torch.randn(16, 3, generator=generator)
            optimizer.zero_grad()
            torch.nn.functional.mse_loss(net(x), y).backward()
            optimizer.step()
        return [p.detach() for p in net.parameters()]

    fused = trained(lambda params: adam(params, lr=1e-2))
    reference = trained(lambda params: torch.optim.Adam(params, lr=1e-2, foreach=False))
    start = trained(lambda params: torch.optim.Adam(params, lr=0.0))
    for a, b, c in zip(fused, reference, start, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
        assert (a - c).abs().max() > 1e-2  # it did train
