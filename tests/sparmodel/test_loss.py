"""The best-of-M smooth-L1 loss, checked against hand-computed values."""

from __future__ import annotations

import pytest
import torch
from sparmodel.loss import agent_weights, per_mode_errors, supervised_mask, trajectory_loss


def _smooth_l1(d: float) -> float:
    d = abs(d)
    return 0.5 * d * d if d < 1.0 else d - 0.5


def test_loss_picks_best_mode_hand_computed():
    # one agent, 2 modes, 3 future steps; step 2 invalid
    future = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    valid = torch.tensor([[True, True, False]])
    traj = torch.zeros(1, 2, 3, 2)
    traj[0, 0] = torch.tensor([[1.5, 0.0], [2.0, 3.0], [100.0, 0.0]])  # errors: .5 ; 3 (y)
    traj[0, 1] = torch.tensor([[0.0, 0.0], [2.0, 0.2], [0.0, 0.0]])  # errors: 1 ; .2
    m0 = (_smooth_l1(0.5) + _smooth_l1(3.0)) / 2  # (0.125 + 2.5) / 2 = 1.3125
    m1 = (_smooth_l1(1.0) + _smooth_l1(0.2)) / 2  # (0.5 + 0.02) / 2 = 0.26
    errs = per_mode_errors(traj, future, valid)
    torch.testing.assert_close(errs, torch.tensor([[m0, m1]]))
    out = trajectory_loss(traj, future, valid, torch.tensor([True]))
    assert out.best_mode.tolist() == [1]
    assert out.loss.item() == pytest.approx(0.26)
    assert out.num_supervised == 1


def test_supervised_rule_and_mean_over_agents():
    """Supervised = visible and >= 1 valid future step; mean over those agents only."""
    future = torch.zeros(4, 2, 2)
    valid = torch.tensor([[True, True], [True, False], [False, False], [True, True]])
    visible = torch.tensor([True, True, True, False])
    assert supervised_mask(visible, valid).tolist() == [True, True, False, False]
    traj = torch.zeros(4, 1, 2, 2)
    traj[0, 0, :, 0] = 0.4  # per step 0.08 -> agent loss 0.08
    traj[1, 0, :, 0] = 2.0  # only step 0 valid: 1.5
    traj[2, 0, :, 0] = 50.0  # no valid future: ignored
    traj[3, 0, :, 0] = 50.0  # not visible: ignored
    out = trajectory_loss(traj, future, valid, visible)
    assert out.num_supervised == 2
    assert out.loss.item() == pytest.approx((0.08 + 1.5) / 2)


def test_no_supervised_agents_gives_zero_loss_with_graph():
    traj = torch.randn(3, 6, 80, 2, requires_grad=True)
    out = trajectory_loss(
        traj,
        torch.zeros(3, 80, 2),
        torch.zeros(3, 80, dtype=torch.bool),
        torch.ones(3, dtype=torch.bool),
    )
    assert out.loss.item() == 0.0 and out.num_supervised == 0
    out.loss.backward()
    assert traj.grad is not None and float(traj.grad.abs().sum()) == 0.0


def test_mode_score_cross_entropy_on_best_mode():
    future = torch.zeros(1, 2, 2)
    valid = torch.ones(1, 2, dtype=torch.bool)
    traj = torch.stack([torch.full((2, 2), 3.0), torch.zeros(2, 2), torch.full((2, 2), 0.5)])[None]
    scores = torch.tensor([[0.0, 1.0, 2.0]])
    out = trajectory_loss(traj, future, valid, torch.tensor([True]), scores, score_weight=0.5)
    ce = -torch.log_softmax(scores, -1)[0, 1]
    assert out.best_mode.tolist() == [1]
    assert out.loss.item() == pytest.approx(0.0 + 0.5 * ce.item(), rel=1e-6)


def test_agent_weights_rule():
    ttp = torch.tensor([True, False, True])
    assert agent_weights(ttp, 1.0) is None  # the paper's mean: no weights at all
    assert agent_weights(ttp, 4.0).tolist() == [4.0, 1.0, 4.0]
    for bad in (0.0, -2.0, float("nan")):
        with pytest.raises(ValueError, match="target_weight must be > 0"):
            agent_weights(ttp, bad)


def test_weighted_loss_is_the_weighted_mean_of_both_terms():
    """sum_i w_i L_i / sum_i w_i for the regression and the score term; unsupervised agents
    carry no weight, whatever theirs."""
    future = torch.zeros(4, 2, 2)
    valid = torch.tensor([[True, True], [True, True], [True, True], [False, False]])
    visible = torch.ones(4, dtype=torch.bool)
    traj = torch.zeros(4, 2, 2, 2)
    traj[0, :, :, 0] = 0.4  # both modes 0.08
    traj[1, :, :, 0] = 2.0  # both modes 1.5 (per step 1.5, x only)
    traj[2, 0, :, 0] = 3.0  # mode 0: 2.5, mode 1: 0 -> best 1
    traj[3, :, :, 0] = 50.0  # no valid future: not supervised
    scores = torch.tensor([[0.0, 1.0], [2.0, 0.0], [0.5, 0.5], [9.0, 9.0]])
    weights = torch.tensor([3.0, 1.0, 1.0, 100.0])
    out = trajectory_loss(traj, future, valid, visible, scores, 0.5, weights=weights)
    ce = -torch.log_softmax(scores, -1)
    best = out.best_mode.tolist()
    assert best == [0, 0, 1]
    ces = [ce[i, b].item() for i, b in enumerate(best)]
    reg = 3 * 0.08 + 1.5 + 0.0
    want = (reg + 0.5 * (3 * ces[0] + ces[1] + ces[2])) / 5.0
    assert out.loss.item() == pytest.approx(want, rel=1e-6)
    assert out.weight_sum == 5.0 and out.num_supervised == 3
    assert out.regression_sum.item() == pytest.approx(reg)
    plain = trajectory_loss(traj, future, valid, visible, scores, 0.5)
    ones = trajectory_loss(traj, future, valid, visible, scores, 0.5, weights=torch.ones(4))
    assert ones.loss.item() == pytest.approx(plain.loss.item(), rel=1e-7)
    assert plain.weight_sum == 3.0 and plain.loss.item() != pytest.approx(want)
