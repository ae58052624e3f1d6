"""IFA loss against hand-computed values, its gradient direction, and the margin bound (hypothesis)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from train.lifelong.ifa import ifa_loss, pairwise_distance

REFS = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # task 0 (old) and task 1 (new), 90 degrees apart


def test_angle_and_cosine_distances_by_hand():
    a = torch.tensor([[1.0, 0.0]])
    b = torch.tensor([[1.0, 1.0]])
    assert pairwise_distance(a, b, "angle").item() == pytest.approx(math.pi / 4, abs=1e-5)
    assert pairwise_distance(a, b, "cosine").item() == pytest.approx(1 - math.sqrt(0.5), abs=1e-6)


def test_zero_when_margin_met():
    # g at 10 deg from its own ref (task 1), 80 deg from the old ref; delta = 0.3 * 90 deg = 27 deg.
    angle = math.radians(80)
    g = torch.tensor([[math.cos(angle), math.sin(angle)]])
    loss = ifa_loss(g, torch.tensor([1]), REFS, [(1, 0)], alpha=0.3)
    assert loss.item() == pytest.approx(0.0, abs=1e-6)


def test_positive_with_hand_computed_value_when_violated():
    # g at 45 deg: d_own = d_other = pi/4, so loss = delta = 0.3 * pi/2.
    g = torch.tensor([[1.0, 1.0]])
    loss = ifa_loss(g, torch.tensor([1]), REFS, [(1, 0)], alpha=0.3)
    assert loss.item() == pytest.approx(0.3 * math.pi / 2, abs=1e-5)
    # cosine variant: d_own = d_other, delta = 0.3 * (1 - cos 90deg) = 0.3
    loss_cos = ifa_loss(g, torch.tensor([1]), REFS, [(1, 0)], alpha=0.3, distance="cosine")
    assert loss_cos.item() == pytest.approx(0.3, abs=1e-6)


def test_samples_of_other_tasks_are_ignored_and_no_pair_gives_none():
    g = torch.tensor([[1.0, 1.0], [5.0, -3.0]])
    only_first = ifa_loss(g, torch.tensor([1, 0]), REFS, [(1, 0)], alpha=0.3)
    assert only_first.item() == pytest.approx(0.3 * math.pi / 2, abs=1e-5)
    assert ifa_loss(g, torch.tensor([0, 0]), REFS, [(1, 0)], alpha=0.3) is None
    assert ifa_loss(g, torch.tensor([1, 1]), REFS, [], alpha=0.3) is None


def test_gradient_step_moves_g_toward_own_reference_and_away_from_other():
    g = torch.tensor([[1.0, 0.6]], requires_grad=True)  # closer to the old ref (task 0)
    before_own = pairwise_distance(g, REFS[1:2]).item()
    before_other = pairwise_distance(g, REFS[0:1]).item()
    loss = ifa_loss(g, torch.tensor([1]), REFS, [(1, 0)], alpha=0.3)
    loss.backward()
    with torch.no_grad():
        g_new = g - 0.1 * g.grad
    assert pairwise_distance(g_new, REFS[1:2]).item() < before_own
    assert pairwise_distance(g_new, REFS[0:1]).item() > before_other


unit_vectors = arrays(np.float64, 8, elements=st.floats(-1, 1, allow_nan=False)).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)


@settings(max_examples=200, deadline=None)
@given(g=unit_vectors, ref_k=unit_vectors, ref_j=unit_vectors)
def test_difference_of_angles_is_bounded_by_reference_angle(g, ref_k, ref_j):
    g, ref_k, ref_j = (torch.tensor(v[None]) for v in (g, ref_k, ref_j))
    diff = pairwise_distance(g, ref_k) - pairwise_distance(g, ref_j)
    assert diff.item() <= pairwise_distance(ref_k, ref_j).item() + 1e-5
