"""LMLS's InfoNCE over F's predictions for many candidate actions, with its gradient computed as it goes.

    L_d = mean_b CrossEntropy([e_b1 .. e_bE, cos(F(i_b, a_b1), g_b), ..., cos(F(i_b, a_bN), g_b)] / tau, y_b)

e are logits computed elsewhere (the positive's cosine in dataset mode; none in pool mode) and y the label.
Written with autograd, every step of the N candidates' scoring (the broadcast add, two ReLUs, two linear
layers, the normalisation, the dot product with the goal) makes a B x N x 128 tensor that is kept for the
backward pass, written once forward and read again backward. At the bench's B = 64 and N = 1,024 each is
32 MiB, larger than the caches, so the step is bound by memory traffic rather than by its matrix products,
and the goal's dot product and the action layer's weight gradient become batched products of width 1 and 3
that BLAS runs far below its speed.

`info_nce` runs a few samples at a time and, because one sample's cross entropy depends only on its own
row of logits, finishes each block's backward pass while the block is still in cache: per block, three
matrix products forward, the block's softmax gradient, then six products backward, with the ReLU masks,
the normalisation and the dot product applied in place. Nothing of size B x N x 128 is kept; what the
backward pass receives is the gradient of each input already summed, scaled by the loss's own gradient.
Its loss, scores and gradients are `reference_info_nce`'s to rounding (tests/test_info_nce.py, with
`torch.autograd.gradcheck` in float64); `benchmarks/bench_training_flops.py` measures the step.

    hidden = relu(W_i i + b_i + W_a a)      W_i, W_a: F's first layer, split (lmls.models.dynamics)
    h2     = relu(W_2 hidden + b_2)
    raw    = W_3 h2 + b_3
    score  = raw . g / max(|raw|, eps)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F

from lmls.models.dynamics import Dynamics

__all__ = ["BLOCK_ROWS", "autograd_only", "info_nce", "reference_info_nce"]

BLOCK_ROWS = 4096
"""Rows (sample x candidate pairs) per block: 4,096 x 128 floats is 2 MiB per tensor, so a block's working set
stays in a core's L2 or the shared L3 cache (chosen with benchmarks/bench_training_flops.py)."""

_EPS = 1e-12  # F.normalize's
_FUSED = [True]  # False within `autograd_only`


@contextlib.contextmanager
def autograd_only() -> Iterator[None]:
    """Within it, `info_nce` is `reference_info_nce` everywhere: the autograd version the fused loss is measured
    against (benchmarks/bench_training_flops.py, benchmarks/bench_negatives.py)."""
    _FUSED.append(False)
    try:
        yield
    finally:
        _FUSED.pop()


def _logits(extra: torch.Tensor | None, scores: torch.Tensor, temperature: float) -> torch.Tensor:
    return (scores if extra is None else torch.cat([extra, scores], dim=1)) / temperature


def reference_info_nce(
    embedded: torch.Tensor,
    actions: torch.Tensor,
    action_weight: torch.Tensor,
    w2: torch.Tensor,
    b2: torch.Tensor,
    w3: torch.Tensor,
    b3: torch.Tensor,
    goal: torch.Tensor,
    extra: torch.Tensor | None,
    labels: torch.Tensor,
    temperature: float,
    chunk: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The same loss and scores in plain autograd (what `Dynamics.forward_candidates` computes, a dot product
    and `F.cross_entropy`). With `chunk`, the candidates are scored that many at a time with activation
    checkpointing, so that nothing of size B x N x hidden is held (`LossConfig.chunk`)."""
    weights = (action_weight, w2, b2, w3, b3)
    count = actions.shape[-2]
    if chunk is None or chunk >= count:
        scores = _reference_scores(embedded, actions, *weights, goal)
    else:
        from torch.utils.checkpoint import checkpoint

        parts = [
            checkpoint(_reference_scores, embedded, actions[..., i : i + chunk, :], *weights, goal, use_reentrant=False)
            for i in range(0, count, chunk)
        ]
        scores = torch.cat(parts, dim=1)
    return F.cross_entropy(_logits(extra, scores, temperature), labels), scores


def _reference_scores(embedded, actions, action_weight, w2, b2, w3, b3, goal) -> torch.Tensor:
    hidden = F.relu(embedded[:, None, :] + actions @ action_weight.T)
    predicted = F.normalize(F.relu(hidden @ w2.T + b2) @ w3.T + b3, dim=-1)
    return (predicted * goal[:, None, :]).sum(-1)


def _relu_backward(grad: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
    """The gradient through a ReLU from its output, in one pass (a boolean mask multiplied in would take three)."""
    return torch.ops.aten.threshold_backward(grad, output, 0.0)


class _InfoNCE(torch.autograd.Function):
    @staticmethod
    def forward(ctx, embedded, actions, action_weight, w2, b2, w3, b3, goal, extra, labels, temperature, block_rows):
        batch, hidden_dim = embedded.shape
        shared = actions.ndim == 2
        count = actions.shape[-2]
        n_extra = 0 if extra is None else extra.shape[1]
        per_block = max(1, block_rows // count)
        rows = min(batch, per_block) * count
        grads = any(ctx.needs_input_grad)
        h1_block = embedded.new_empty(rows, hidden_dim)
        h2_block = embedded.new_empty(rows, w2.shape[0])
        unit_block = embedded.new_empty(rows, w3.shape[0])
        inverse_block = embedded.new_empty(rows)
        scores = embedded.new_empty(batch, count)
        loss = embedded.new_zeros(())
        w2_t, w3_t = w2.T, w3.T
        shared_share = actions @ action_weight.T if shared else None  # (N, hidden), once
        if grads:
            d_embedded, d_goal = torch.empty_like(embedded), torch.empty_like(goal)
            d_extra = None if extra is None else torch.empty_like(extra)
            d_w2, d_b2 = torch.zeros_like(w2), w2.new_zeros(w2.shape[0])
            d_w3, d_b3 = torch.zeros_like(w3), w3.new_zeros(w3.shape[0])
            # the action weight's gradient as (|a|, H) = a^T d: BLAS is several times faster in this order than d^T a;
            # shared candidates sum d over the batch first, per candidate
            d_shared = embedded.new_zeros(count, hidden_dim) if shared else None
            d_action_weight_t = None if shared else action_weight.new_zeros(action_weight.shape[1], hidden_dim)
        for start in range(0, batch, per_block):
            stop = min(batch, start + per_block)
            k = stop - start
            h1 = h1_block[: k * count].view(k, count, hidden_dim)
            if shared:
                torch.add(shared_share[None], embedded[start:stop, None, :], out=h1)
            else:
                torch.matmul(actions[start:stop], action_weight.T, out=h1)
                h1 += embedded[start:stop, None, :]
            h1.relu_()
            h1 = h1.view(-1, hidden_dim)
            h2 = torch.addmm(b2, h1, w2_t, out=h2_block[: k * count]).relu_()
            unit = torch.addmm(b3, h2, w3_t, out=unit_block[: k * count])
            inverse = torch.linalg.vector_norm(unit, dim=1, out=inverse_block[: k * count])
            inverse.clamp_(min=_EPS).reciprocal_()
            unit *= inverse[:, None]
            block_scores = scores[start:stop]
            g = goal[start:stop]
            torch.bmm(unit.view(k, count, -1), g[:, :, None], out=block_scores[:, :, None])
            block_extra = None if extra is None else extra[start:stop]
            log_p = torch.log_softmax(_logits(block_extra, block_scores, temperature), dim=1)
            block_labels = labels[start:stop, None]
            loss -= log_p.gather(1, block_labels).sum()
            if not grads:
                continue
            # d CE / d logits = softmax - one-hot, over the batch mean and through the temperature
            d_logits = log_p.exp_()
            d_logits.scatter_add_(1, block_labels, d_logits.new_full((k, 1), -1.0))
            d_logits /= batch * temperature
            if d_extra is not None:
                d_extra[start:stop] = d_logits[:, :n_extra]
            ds = d_logits[:, n_extra:]  # (k, N)
            # score = unit . g with unit = raw / |raw|: d raw = (g - score * unit) * ds / |raw|
            torch.bmm(ds[:, None, :], unit.view(k, count, -1), out=d_goal[start:stop, None, :])
            d_raw = torch.addcmul(g[:, None, :], unit.view(k, count, -1), block_scores[:, :, None], value=-1.0)
            d_raw *= (ds * inverse.view(k, count))[..., None]
            d_raw = d_raw.view(-1, w3.shape[0])
            d_w3.addmm_(d_raw.T, h2)
            d_b3 += d_raw.sum(0)
            d_h2 = _relu_backward(d_raw @ w3, h2)
            d_w2.addmm_(d_h2.T, h1)
            d_b2 += d_h2.sum(0)
            d_h1 = _relu_backward(d_h2 @ w2, h1).view(k, count, hidden_dim)
            torch.sum(d_h1, dim=1, out=d_embedded[start:stop])
            if shared:
                d_shared += d_h1.sum(0)
            else:
                block_actions = actions[start:stop].reshape(-1, actions.shape[-1])
                d_action_weight_t.addmm_(block_actions.T, d_h1.view(-1, hidden_dim))
        loss /= batch
        ctx.mark_non_differentiable(scores)
        if grads:
            if shared:
                d_action_weight_t = actions.T @ d_shared
            ctx.has_extra = d_extra is not None
            kept = (d_embedded, d_action_weight_t.T, d_w2, d_b2, d_w3, d_b3, d_goal)
            ctx.save_for_backward(*kept, *([d_extra] if d_extra is not None else []))
        return loss, scores

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_loss, _grad_scores):
        d_embedded, d_action_weight, d_w2, d_b2, d_w3, d_b3, d_goal, *rest = (t * grad_loss for t in ctx.saved_tensors)
        d_extra = rest[0] if ctx.has_extra else None
        return d_embedded, None, d_action_weight, d_w2, d_b2, d_w3, d_b3, d_goal, d_extra, None, None, None


def info_nce(
    dynamics: Dynamics,
    embeddings: torch.Tensor,
    candidates: torch.Tensor,
    goals: torch.Tensor,
    extra: torch.Tensor | None,
    labels: torch.Tensor,
    temperature: float,
    chunk: int | None = None,
    block_rows: int = BLOCK_ROWS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean cross entropy of [extra, cos(F(i, a), g) for every candidate] / temperature at the labels, and
    the candidates' (B, N) cosines (without a gradient).

    embeddings: (B, D) i_t; candidates: (B, N, |a|) per sample or (N, |a|) shared, raw actions; goals: (B, D)
    unit embeddings; extra: (B, E) logits placed before the candidates' (or None); labels: (B,) indices into
    the E + N logits. Candidates get no gradient. On a GPU, in other dtypes than float32 and float64, and
    under autocast (whose casts apply to autograd's ops) it is `reference_info_nce`, with `chunk`; elsewhere its
    memory is one block's whatever N is, and `chunk` is not needed."""
    terms = (*dynamics.candidate_terms(embeddings, candidates), goals)
    plain = embeddings.device.type != "cpu" or embeddings.dtype not in (torch.float32, torch.float64)
    if plain or not _FUSED[-1] or torch.is_autocast_enabled("cpu"):
        return reference_info_nce(*terms, extra, labels, temperature, chunk)
    tensors = [t.contiguous() for t in terms]
    if extra is not None:
        extra = extra.contiguous()
    return _InfoNCE.apply(*tensors, extra, labels, float(temperature), block_rows)
