"""The host worker's pure parts, under the main venv (gymnasium; MetaWorld is covered from Rust, tests/host.rs)."""

import numpy as np
import pytest

from host_env.worker import GymEnv, scale_action


def test_actions_in_unit_box_pass_unchanged():
    a = np.array([-1.0, 0.3, 1.0], np.float32)
    ones = np.ones(3, np.float32)
    assert scale_action(a, -ones, ones) is a


def test_actions_map_linearly_onto_finite_bounds():
    low, high = np.array([-2.0, 0.0], np.float32), np.array([2.0, 10.0], np.float32)
    out = scale_action(np.array([-1.0, 0.5], np.float32), low, high)
    np.testing.assert_allclose(out, [-2.0, 7.5])
    np.testing.assert_allclose(scale_action(np.array([1.0, -1.0], np.float32), low, high), [2.0, 0.0])


def test_a_discrete_action_space_is_refused_by_name():
    with pytest.raises(TypeError, match="CartPole-v1 has a Discrete action space"):
        GymEnv("CartPole-v1", {}, 0, 10)
