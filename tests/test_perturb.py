"""Execution pushes of demonstration generation (``pipeline.demos.perturb``)."""

from __future__ import annotations

import numpy as np
import pytest

from featurestore.errors import InputError
from pipeline.demos.perturb import ActionPusher, PushConfig
from sim.experts.motion import GRIP_CLOSE, GRIP_OPEN


def _action(grip: float) -> np.ndarray:
    return np.array([0.2, -0.1, 0.05, 0.0, 0.0, 0.1, grip])


def test_disabled_pusher_returns_the_expert_action_unchanged():
    pusher = ActionPusher(PushConfig(), seed=3)
    for t in range(200):
        a = _action(GRIP_OPEN)
        assert pusher(t, a) is a
    assert pusher.pushes == [] and pusher.pushed_steps == 0


def test_pushes_move_only_translation_and_are_recorded():
    config = PushConfig(rate=0.2, min_steps=3, max_steps=5, magnitude=0.5)
    pusher = ActionPusher(config, seed=1)
    executed = np.stack([pusher(t, _action(GRIP_OPEN)) for t in range(300)])
    expert = _action(GRIP_OPEN)
    moved = np.any(executed[:, :3] != expert[:3], axis=1)
    assert moved.sum() == pusher.pushed_steps > 0
    np.testing.assert_array_equal(executed[:, 3:], np.broadcast_to(expert[3:], (300, 4)))
    for push in pusher.pushes:
        assert config.min_steps <= push["steps"] <= config.max_steps
        assert np.linalg.norm(push["vector"]) == pytest.approx(config.magnitude, abs=1e-3)
        window = executed[push["step"] : push["step"] + push["steps"], :3]
        np.testing.assert_allclose(
            window - expert[:3], np.broadcast_to(push["vector"], window.shape), atol=1e-3
        )
    assert np.all(np.abs(executed[:, :3]) <= 1.0)


def test_no_push_while_the_gripper_closes_and_a_push_stops_when_it_does():
    pusher = ActionPusher(PushConfig(rate=1.0, min_steps=10, max_steps=10), seed=0)
    first = pusher(0, _action(GRIP_OPEN))
    assert pusher.remaining == 9 and not np.array_equal(first, _action(GRIP_OPEN))
    for t in range(1, 50):
        a = _action(GRIP_CLOSE)
        assert pusher(t, a) is a
    assert len(pusher.pushes) == 1


def test_same_seed_same_pushes_and_the_stream_differs_by_seed():
    def pushes(seed: int) -> list[dict]:
        pusher = ActionPusher(PushConfig(rate=0.1), seed=seed)
        for t in range(200):
            pusher(t, _action(GRIP_OPEN))
        return pusher.pushes

    assert pushes(7) == pushes(7)
    assert pushes(7) != pushes(8)


@pytest.mark.parametrize(
    "kwargs, word",
    [({"rate": 1.5}, "rate"), ({"min_steps": 5, "max_steps": 2}, "steps"), ({"magnitude": 0.0}, "magnitude")],
)
def test_bad_push_settings_are_refused_by_name(kwargs, word):
    with pytest.raises(InputError, match=word):
        PushConfig(**kwargs)
