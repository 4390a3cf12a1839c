"""patchwrap.finetune.losses against hand computation."""

from __future__ import annotations

import math

import pytest
import torch

from patchwrap.finetune.losses import CanonicalL1Loss, NoValidPixelsError, ScaleInvariantLoss, SILogLoss


def test_silog_matches_the_bts_code_form():
    target = torch.tensor([[[10.0, 20.0], [40.0, 0.0]]])
    pred = torch.tensor([[[12.0, 20.0], [20.0, 5.0]]])  # the last pixel has no ground truth
    g = torch.log(torch.tensor([1.2, 1.0, 0.5]))
    expected = 10 * math.sqrt(float((g ** 2).mean() - 0.85 * g.mean() ** 2))
    assert float(SILogLoss()(pred, target)) == pytest.approx(expected, rel=1e-6)
    printed = 10 * math.sqrt(float((g ** 2).mean())) - 0.85 * float(g.mean()) ** 2  # the paper's typography
    assert abs(expected - printed) > 0.1


def test_scale_invariance_at_lambda_one():
    target = torch.rand(2, 8, 8) * 50 + 1
    pred = target * torch.exp(torch.randn(2, 8, 8) * 0.1)
    loss = ScaleInvariantLoss(alpha=1.0, lam=1.0)
    assert float(loss(pred * 3.0, target)) == pytest.approx(float(loss(pred, target)), rel=1e-4)


def test_per_image_form_averages_images():
    target = torch.full((2, 4, 4), 10.0)
    pred = target.clone()
    pred[0] *= torch.tensor([1.1, 0.9, 1.0, 1.2]).view(1, 4)
    pred[1, :, :2] *= 2.0
    loss = ScaleInvariantLoss(alpha=1.0, lam=0.5, per_image=True)

    def one(p, t):
        g = torch.log(p) - torch.log(t)
        return math.sqrt(float((g ** 2).mean() - 0.5 * g.mean() ** 2))

    assert float(loss(pred, target)) == pytest.approx((one(pred[0], target[0]) + one(pred[1], target[1])) / 2, rel=1e-6)
    assert float(ScaleInvariantLoss(1.0, 0.5)(pred, target)) != pytest.approx(float(loss(pred, target)), rel=1e-3)


def test_range_and_mask_and_empty_batches():
    target = torch.tensor([[[10.0, 90.0, 5.0]]])
    pred = torch.tensor([[[11.0, 1.0, 5.0]]])
    mask = torch.tensor([[[True, True, False]]])
    g = math.log(1.1)
    assert float(SILogLoss(alpha=1.0, lam=0.0)(pred, target, mask)) == pytest.approx(abs(g), rel=1e-6)
    with pytest.raises(NoValidPixelsError):
        SILogLoss()(pred, torch.zeros_like(target))
    with pytest.raises(ValueError, match="same shape"):
        SILogLoss()(pred, target[..., :2])


def test_canonical_l1_over_the_gru_sequence():
    target = torch.full((1, 2, 2), 10.0)
    seq = [target + 4.0, target + 2.0, target + 1.0]
    expected = 0.81 * 4.0 + 0.9 * 2.0 + 1.0 * 1.0
    assert float(CanonicalL1Loss()(seq, target)) == pytest.approx(expected)
    assert float(CanonicalL1Loss()(seq[-1], target)) == pytest.approx(1.0)


def test_gradients_flow():
    pred = (torch.rand(2, 6, 6) * 20 + 1).requires_grad_()
    SILogLoss()(pred, torch.rand(2, 6, 6) * 20 + 1).backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0
