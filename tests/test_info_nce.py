"""The fused InfoNCE is the loss plain autograd gives: the same loss, scores and gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lmls.models.dynamics import Dynamics
from lmls.training.config import LossConfig
from lmls.training.info_nce import _InfoNCE, info_nce, reference_info_nce
from lmls.training.losses import lmls_loss


def _inputs(shared: bool, extra: int, dtype: torch.dtype, batch: int = 7, count: int = 33, hidden: int = 16):
    """Random weights and inputs in `_InfoNCE`'s order, every one that takes a gradient a leaf that wants one."""
    dim = 12
    generator = torch.Generator().manual_seed(3)

    def leaf(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, dtype=dtype, generator=generator).requires_grad_()

    actions = torch.randn(*((count, 3) if shared else (batch, count, 3)), dtype=dtype, generator=generator)
    goal = F.normalize(torch.randn(batch, dim, dtype=dtype, generator=generator), dim=-1).requires_grad_()
    weights = (leaf(hidden, 3), leaf(hidden, hidden), leaf(hidden), leaf(dim, hidden), leaf(dim))
    logits = leaf(batch, extra) if extra else None
    labels = torch.randint(0, extra + count, (batch,), generator=generator)
    return leaf(batch, hidden), actions, *weights, goal, logits, labels


def _differentiable(inputs) -> list[torch.Tensor]:
    return [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]


def _loss_scores_and_gradients(loss_of, inputs) -> list[torch.Tensor]:
    loss, scores = loss_of(*inputs)
    (1.7 * loss).backward()  # a loss gradient other than 1, as a weighted sum of losses gives
    out = [loss.detach(), scores.detach()] + [t.grad.clone() for t in _differentiable(inputs)]
    for t in _differentiable(inputs):
        t.grad = None
    return out


@pytest.mark.parametrize("shared", [False, True], ids=["per-sample", "shared"])
@pytest.mark.parametrize("extra", [0, 1, 2], ids=["pool-mode", "positive", "two-extra"])
@pytest.mark.parametrize("block_rows", [1, 70, 4096], ids=["one-sample-blocks", "uneven-blocks", "one-block"])
def test_loss_scores_and_every_gradient_are_autograds(shared: bool, extra: int, block_rows: int) -> None:
    inputs = _inputs(shared, extra, torch.float64)
    ours = _loss_scores_and_gradients(lambda *x: _InfoNCE.apply(*x, 0.3, block_rows), inputs)
    theirs = _loss_scores_and_gradients(lambda *x: reference_info_nce(*x, 0.3), inputs)
    assert len(ours) == len(theirs) == 2 + 7 + (extra > 0)  # loss, scores, and each input with a gradient
    for mine, reference in zip(ours, theirs, strict=True):
        torch.testing.assert_close(mine, reference, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shared", [False, True], ids=["per-sample", "shared"])
def test_gradcheck(shared: bool) -> None:
    *tensors, labels = _inputs(shared, 1, torch.float64, batch=3, count=5, hidden=4)
    assert torch.autograd.gradcheck(lambda *x: _InfoNCE.apply(*x, labels, 0.5, 6)[0], tensors)


def test_without_gradients_it_only_scores() -> None:
    """Under no_grad (validation losses) the loss and scores are the same and nothing is kept for a backward pass."""
    inputs = _inputs(False, 1, torch.float64)
    with torch.no_grad():
        loss, scores = _InfoNCE.apply(*inputs, 0.3, 70)
        reference_loss, reference_scores = reference_info_nce(*inputs, 0.3)
    assert not loss.requires_grad and loss.grad_fn is None
    torch.testing.assert_close(loss, reference_loss, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(scores, reference_scores, rtol=1e-12, atol=1e-12)


def test_a_zero_prediction_is_scored_zero_as_normalize_does() -> None:
    """F.normalize divides by max(|x|, eps); a prediction of exactly zero scores 0 with a finite gradient."""
    embedded, actions, action_weight, w2, b2, w3, b3, goal, extra, labels = _inputs(False, 1, torch.float64)
    with torch.no_grad():
        w3.zero_()
        b3.zero_()
    loss, scores = _InfoNCE.apply(embedded, actions, action_weight, w2, b2, w3, b3, goal, extra, labels, 0.3, 70)
    loss.backward()
    assert torch.equal(scores, torch.zeros_like(scores))
    assert torch.isfinite(w3.grad).all() and torch.isfinite(embedded.grad).all()


def _dynamics() -> Dynamics:
    torch.manual_seed(0)
    dynamics = Dynamics(embedding_dim=32, action_dim=3, hidden_dim=32)
    dynamics.set_action_stats(torch.tensor([0.1, -0.2, 0.0]), torch.tensor([0.5, 1.5, 1.0]))
    return dynamics


@pytest.mark.parametrize("mode", ["negatives", "shared-negatives", "pool"])
def test_lmls_loss_is_the_formula_through_fs_own_forward(mode: str) -> None:
    """`lmls_loss` against L_d written from F's own forward_candidates, a dot product and cross entropy, in
    float32: the loss, its top-1 and the gradient of every one of F's weights agree to float32 rounding."""
    dynamics = _dynamics()
    z_t, z_next, z_goal = (F.normalize(torch.randn(16, 32), dim=-1) for _ in range(3))
    actions = torch.randn(16, 3)
    candidates = torch.randn(64, 3) if mode != "negatives" else torch.randn(16, 64, 3)
    config = LossConfig(temperature=0.1, dynamics_weight=2.0)
    labels = torch.randint(0, 64, (16,))
    kind = {"pool": candidates, "pool_labels": labels} if mode == "pool" else {"negatives": candidates}

    def formula() -> tuple[torch.Tensor, torch.Tensor]:
        positive = dynamics(z_t, actions)
        predicted = dynamics.forward_candidates(z_t, dynamics.action_features(candidates))
        scores = torch.einsum("bnd,bd->bn", predicted, z_goal)
        if mode == "pool":
            logits, target = scores, labels
        else:
            logits, target = torch.cat([(positive * z_goal).sum(-1, keepdim=True), scores], 1), torch.zeros_like(labels)
        logits = logits / config.temperature
        loss = F.cross_entropy(logits, target) + config.dynamics_weight * F.mse_loss(positive, z_next)
        return loss, (logits.argmax(1) == target).float().mean()

    def loss_and_gradients(loss_of) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        dynamics.zero_grad()
        loss, top1 = loss_of()
        loss.backward()
        return loss.detach(), torch.as_tensor(top1), [p.grad.clone() for p in dynamics.parameters()]

    def lmls() -> tuple[torch.Tensor, float]:
        loss, parts = lmls_loss(dynamics, z_t, actions, z_next, z_goal, config, **kind)
        return loss, parts["top1"]

    ours = loss_and_gradients(lmls)
    theirs = loss_and_gradients(formula)
    torch.testing.assert_close(ours[0], theirs[0], rtol=1e-5, atol=1e-6)
    assert float(ours[1]) == pytest.approx(float(theirs[1]))
    for mine, reference in zip(ours[2], theirs[2], strict=True):
        torch.testing.assert_close(mine, reference, rtol=1e-4, atol=1e-6)


def test_under_autocast_and_in_chunks_it_is_autocasts_reference() -> None:
    """bf16 autocast (`lmls train --precision bf16`) keeps autograd's ops, which autocast knows how to cast; there
    `chunk` scores the candidates a chunk at a time with the same result."""
    dynamics = _dynamics()
    z_t, z_goal = (F.normalize(torch.randn(8, 32), dim=-1) for _ in range(2))
    candidates, labels = torch.randn(8, 40, 3), torch.randint(0, 40, (8,))
    with torch.autocast("cpu", torch.bfloat16):
        ours = info_nce(dynamics, z_t, candidates, z_goal, None, labels, 0.1)
        chunked = info_nce(dynamics, z_t, candidates, z_goal, None, labels, 0.1, chunk=16)
        theirs = reference_info_nce(*dynamics.candidate_terms(z_t, candidates), z_goal, None, labels, 0.1)
    assert torch.equal(ours[1], theirs[1]) and torch.equal(ours[0], theirs[0])
    torch.testing.assert_close(chunked[1], theirs[1])
    fused = info_nce(dynamics, z_t, candidates, z_goal, None, labels, 0.1)
    assert not torch.equal(ours[1], fused[1])  # bf16 rounding: the fused fp32 loss did not run under autocast
