"""Loss functions of both stages, as small pure functions (no reduction inside).

Every function returns the *element-wise* loss (same shape as its input, or
the input without its class axis); the caller weights, sums and normalises,
so that the normalisation the paper states (``L_part / N_pos``, ``L_box /
M_pos``) stays visible at the call site. The sine-difference of the heading
residual is ``parta2.geometry.coders.add_sin_difference``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "sigmoid_focal_loss",
    "smooth_l1",
    "binary_cross_entropy_probs",
    "weighted_sum",
]


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Sigmoid focal loss (Lin et al.; paper eq. eq:fl), element-wise.

    ``FL = -alpha_t (1 - p_t)^gamma log(p_t)`` with ``p_t = p`` for a target 1
    and ``1 - p`` for a target 0, ``alpha_t = alpha`` resp. ``1 - alpha``.

    Args:
        logits: (..., K) raw scores.
        targets: (..., K) in {0, 1} (soft targets in [0, 1] also work).
    Returns:
        (..., K) loss, float32 or the logits' dtype.
    """
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1.0 - p) * (1.0 - targets)
    alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)
    return alpha_t * (1.0 - p_t).pow(gamma) * ce


def smooth_l1(pred: Tensor, target: Tensor, beta: float = 1.0 / 9.0) -> Tensor:
    """Smooth-L1 (Huber / beta), element-wise; ``beta`` = 0 is plain L1.

    ``0.5 d^2 / beta`` for ``|d| < beta``, ``|d| - 0.5 beta`` otherwise.
    Targets that are NaN (e.g. padding) give 0 loss and 0 gradient.
    """
    diff = pred - target
    diff = torch.where(torch.isnan(target), torch.zeros_like(diff), diff)
    n = diff.abs()
    if beta < 1e-5:
        return n
    return torch.where(n < beta, 0.5 * n * n / beta, n - 0.5 * beta)


def binary_cross_entropy_probs(probs: Tensor, targets: Tensor, eps: float = 1e-6) -> Tensor:
    """BCE of probabilities (already through a sigmoid), element-wise, clamped to [eps, 1-eps].

    Use :func:`torch.nn.functional.binary_cross_entropy_with_logits` when the
    logits are at hand (numerically better); this one exists for terms whose
    prediction is a probability by construction.
    """
    p = probs.clamp(eps, 1.0 - eps)
    return -(targets * torch.log(p) + (1.0 - targets) * torch.log(1.0 - p))


def weighted_sum(loss: Tensor, weights: Tensor, normalizer: Tensor | float) -> Tensor:
    """``sum(loss * weights) / max(normalizer, 1)`` — a scalar that keeps the graph.

    With all weights zero (a frame without ground truth) the result is an
    exact 0 that still back-propagates (zero gradients).

    Args:
        loss: (...,) or (..., C) element-wise loss.
        weights: broadcastable to ``loss``.
        normalizer: count of positives (tensor or number).
    """
    if not torch.is_tensor(normalizer):
        normalizer = torch.tensor(float(normalizer), device=loss.device)
    normalizer = normalizer.to(loss.dtype).clamp(min=1.0)
    while weights.dim() < loss.dim():
        weights = weights.unsqueeze(-1)
    return (loss * weights).sum() / normalizer
