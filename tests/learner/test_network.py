"""The Q network: paper sizes, and the numpy forward pass equals the torch one for every size."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from learner.core.fit import StackedMLP
from learner.core.network import ARCHITECTURES, INIT_RANGE, count_parameters, init_weights, lane_weights, layer_sizes
from protocol.policy import GreedyPolicy, forward_numpy, greedy_actions_numpy, q_values_numpy

torch.set_num_threads(1)
SIZES = sorted(ARCHITECTURES)


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-0.7, 0.7, n), rng.uniform(-0.04, 0.04, n), np.round(rng.uniform(-1, 1, n), 1)])


def torch_q(net: StackedMLP, states: np.ndarray) -> np.ndarray:
    """(lanes, k, 2) Q values from the torch network for (lanes, k, 3) states."""
    lanes, k, _ = states.shape
    rows = np.concatenate([np.concatenate([states, np.full((lanes, k, 1), action)], axis=2) for action in (0, 1)], axis=1)
    out = net.forward(torch.tensor(np.swapaxes(rows, 1, 2), dtype=torch.float32)).numpy()
    return np.stack([out[:, :k], out[:, k:]], axis=2)


def test_the_paper_sizes():
    assert SIZES == [39, 61, 91, 121, 171]
    for parameters, sizes in ARCHITECTURES.items():
        assert sizes[0] == 4 and sizes[-1] == 1
        assert count_parameters(sizes) == parameters
        # counted independently from the arrays that are actually made
        made = init_weights(sizes, np.random.default_rng(0), lanes=1)
        assert sum(w.size + b.size for w, b in made) == parameters
        assert layer_sizes(parameters) == sizes


def test_unknown_size_names_the_choices():
    with pytest.raises(ValueError, match="40.*39, 61, 91, 121, 171"):
        layer_sizes(40)


@pytest.mark.parametrize("parameters", SIZES)
def test_init_shapes_range_and_seeding(parameters):
    sizes = ARCHITECTURES[parameters]
    layers = init_weights(sizes, np.random.default_rng(3), lanes=4)
    for (w, b), fan_in, fan_out in zip(layers, sizes[:-1], sizes[1:]):
        assert w.shape == (4, fan_in, fan_out) and b.shape == (4, 1, fan_out)
        assert w.dtype == np.float32 and np.abs(w).max() <= INIT_RANGE and np.abs(b).max() <= INIT_RANGE
    again = init_weights(sizes, np.random.default_rng(3), lanes=4)
    assert all(np.array_equal(w, w2) and np.array_equal(b, b2) for (w, b), (w2, b2) in zip(layers, again))
    assert not np.array_equal(layers[0][0][0], layers[0][0][1])  # lanes differ


@pytest.mark.parametrize("parameters", SIZES)
def test_numpy_and_torch_forward_agree(parameters):
    rng = np.random.default_rng(parameters)
    lanes = 3
    stacked = init_weights(ARCHITECTURES[parameters], rng, lanes)
    # larger weights than the initial ones too, so the sigmoids leave their linear middle
    stacked = [(w * 4, b * 4) for w, b in stacked]
    net = StackedMLP(stacked)
    states = random_states(rng, lanes * 50).reshape(lanes, 50, 3)
    expected = torch_q(net, states)
    for lane in range(lanes):
        weights = lane_weights(stacked, lane)
        q = q_values_numpy(weights, states[lane])
        np.testing.assert_allclose(q, expected[lane], rtol=1e-5, atol=1e-6)
        inputs = np.column_stack([states[lane], np.ones(50)])
        np.testing.assert_allclose(forward_numpy(weights, inputs), expected[lane, :, 1], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(greedy_actions_numpy(weights, states[lane]), (q[:, 1] < q[:, 0]).astype(int))
    policy = GreedyPolicy(stacked)
    np.testing.assert_allclose(policy.q_values(states.astype(np.float32)), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(policy(states), (expected[..., 1] < expected[..., 0]).astype(int))


def test_stacked_policy_scales_each_lane():
    rng = np.random.default_rng(1)
    stacked = init_weights(ARCHITECTURES[61], rng, lanes=2)
    scale = np.array([[1.0, 1.0, 1.0], [2.0, 25.0, 1.0]])
    states = random_states(rng, 20).reshape(2, 10, 3)
    scaled_q = GreedyPolicy(stacked, scale).q_values(states)
    for lane in range(2):
        np.testing.assert_allclose(scaled_q[lane], q_values_numpy(lane_weights(stacked, lane), states[lane] * scale[lane]),
                                   rtol=1e-5, atol=1e-6)


def test_ties_go_to_action_zero():
    # the action input has no weight, so both actions get the same Q
    sizes = ARCHITECTURES[39]
    weights = lane_weights(init_weights(sizes, np.random.default_rng(0), 1), 0)
    weights[0][0][3, :] = 0.0
    states = random_states(np.random.default_rng(1), 30)
    q = q_values_numpy(weights, states)
    np.testing.assert_array_equal(q[:, 0], q[:, 1])
    assert (greedy_actions_numpy(weights, states) == 0).all()
    stacked = [(w[None], b[None, None]) for w, b in weights]
    assert (GreedyPolicy(stacked)(states[None]) == 0).all()


def test_outputs_lie_in_the_unit_interval_even_for_huge_inputs():
    weights = lane_weights(init_weights(ARCHITECTURES[91], np.random.default_rng(0), 1), 0)
    with warnings.catch_warnings():  # the overflow of exp must stay silent and harmless
        warnings.simplefilter("error")
        q = q_values_numpy(weights, np.array([[1e6, -1e6, 1e6], [0.0, 0.0, 0.0]]))
    assert np.isfinite(q).all() and (q >= 0).all() and (q <= 1).all()


def test_torch_layers_round_trip():
    stacked = init_weights(ARCHITECTURES[121], np.random.default_rng(2), lanes=3)
    back = StackedMLP(stacked).numpy_layers()
    for (w, b), (w2, b2) in zip(stacked, back):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)


def test_a_policy_reads_the_features_it_names():
    """A network over (pos, vel, voltage, pending) acts on those four columns, in that order."""
    from protocol.policy import FEATURES, check_chain, feature_columns

    sizes = (5, 6, 1)
    stacked = init_weights(sizes, np.random.default_rng(7), 1)
    weights = lane_weights(stacked, 0)
    check_chain(weights, inputs=4)
    policy = GreedyPolicy(stacked, features=FEATURES)
    assert list(policy.columns) == [0, 1, 2, 3]
    states = np.random.default_rng(8).uniform(-0.5, 0.5, (50, 4))
    np.testing.assert_allclose(policy.q_values(states[None])[0], q_values_numpy(weights, states), rtol=1e-5, atol=1e-6)
    assert list(feature_columns(("pending", "pos"))) == [3, 0]
    for bad in (("pos", "pos"), ("pos", "speed"), ()):
        with pytest.raises(ValueError, match="features must be distinct names"):
            feature_columns(bad)
    with pytest.raises(ValueError, match="first layer takes 5 inputs; 3 features"):
        GreedyPolicy(stacked)  # the paper's three features do not fit a five-input network
    with pytest.raises(ValueError, match="layer 0 has weight"):
        check_chain(weights, inputs=3)
