"""Full-batch Rprop on stacked networks: hand-written gradients, convergence, frozen and independent lanes."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest
import torch

from learner.core import fused
from learner.core.fit import RpropSettings, StackedMLP, StackedRprop, fit
from learner.core.network import ARCHITECTURES, init_weights
from tests.autograd_reference import autograd_reference

torch.set_num_threads(1)


def regression_problem(lanes: int, rows: list[int], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x, target, row_weight) for ``lanes`` lanes, lane i with rows[i] real rows and zero-weight padding."""
    rng = np.random.default_rng(seed)
    width = max(rows)
    x = rng.uniform(-1, 1, (lanes, 4, width)).astype(np.float32)
    # a smooth target in (0, 1) a small sigmoid net can approximate
    target = (0.5 + 0.3 * np.tanh(x[:, 0] - 0.5 * x[:, 1] + x[:, 2] * x[:, 3])).astype(np.float32)
    weight = np.zeros((lanes, width), np.float32)
    for lane, count in enumerate(rows):
        weight[lane, :count] = 1.0 / count
        x[lane, :, count:] = 0.0
        target[lane, count:] = 0.0
    return torch.from_numpy(x), torch.from_numpy(target), torch.from_numpy(weight)


def flat(values: torch.Tensor | list[torch.Tensor]) -> torch.Tensor:
    """(lanes, parameters) from a flat tensor or from per-layer tensors in (W0, b0, W1, b1, ...) order."""
    return values if isinstance(values, torch.Tensor) else torch.cat([v.flatten(1) for v in values], dim=1)


@pytest.mark.parametrize("parameters", sorted(ARCHITECTURES))
def test_hand_written_gradients_match_autograd(parameters):
    layers = init_weights(ARCHITECTURES[parameters], np.random.default_rng(parameters), lanes=3)
    layers = [(w * 3, b * 3) for w, b in layers]  # away from the sigmoids' linear middle
    x, target, row_weight = regression_problem(3, [40, 25, 33], seed=parameters)
    loss, grads = StackedMLP(layers).loss_and_gradients(x, target, row_weight)
    _, expected_loss, expected_grads = autograd_reference(layers, x, target, row_weight)
    np.testing.assert_allclose(loss.numpy(), expected_loss.numpy(), rtol=1e-5)
    got, expected = flat(grads), flat(expected_grads)
    assert got.shape == (3, parameters)
    np.testing.assert_allclose(got.numpy(), expected.numpy(), rtol=1e-4, atol=1e-7)


def test_padding_rows_do_not_count():
    layers = init_weights(ARCHITECTURES[61], np.random.default_rng(0), lanes=1)
    x, target, row_weight = regression_problem(1, [30], seed=1)
    padded_x = torch.cat([x, torch.rand(1, 4, 20)], dim=2)  # junk rows of weight zero
    padded_target = torch.cat([target, torch.rand(1, 20)], dim=1)
    padded_weight = torch.cat([row_weight, torch.zeros(1, 20)], dim=1)
    net = StackedMLP(layers)
    loss, grads = net.loss_and_gradients(x, target, row_weight)
    padded_loss, padded_grads = net.loss_and_gradients(padded_x, padded_target, padded_weight)
    torch.testing.assert_close(loss, padded_loss)
    torch.testing.assert_close(flat(grads), flat(padded_grads))


def test_rprop_fit_lowers_the_loss():
    layers = init_weights(ARCHITECTURES[91], np.random.default_rng(4), lanes=2)
    x, target, row_weight = regression_problem(2, [200, 150], seed=4)
    net = StackedMLP(layers)
    initial, _ = net.loss_and_gradients(x, target, row_weight)
    settings = RpropSettings(max_epochs=200)
    report = fit(net, StackedRprop(net, settings), x, target, row_weight, settings)
    final, _ = net.loss_and_gradients(x, target, row_weight)
    np.testing.assert_array_equal(report.epochs, [200, 200])
    assert (final.numpy() < 0.25 * initial.numpy()).all(), (initial, final)
    # the report's loss is that of the last epoch evaluated, before its update
    assert (report.loss >= final.numpy() - 1e-6).all() and (report.loss < initial.numpy()).all()


def test_each_lane_keeps_its_epoch_budget():
    layers = init_weights(ARCHITECTURES[39], np.random.default_rng(5), lanes=3)
    x, target, row_weight = regression_problem(3, [50, 50, 50], seed=5)
    net = StackedMLP(layers)
    settings = RpropSettings(max_epochs=30)
    report = fit(net, StackedRprop(net, settings), x, target, row_weight, settings, max_epochs=np.array([1, 12, 30]))
    np.testing.assert_array_equal(report.epochs, [1, 12, 30])
    # a budget of one epoch evaluates the loss but never updates: that lane is untouched
    for (w, b), (w0, b0) in zip(net.numpy_layers(), layers):
        np.testing.assert_array_equal(w[0], w0[0])
        np.testing.assert_array_equal(b[0], b0[0])
        assert not np.array_equal(w[2], w0[2])


def test_convergence_stops_a_lane_early():
    layers = init_weights(ARCHITECTURES[61], np.random.default_rng(6), lanes=2)
    x, target, row_weight = regression_problem(2, [80, 80], seed=6)
    target[1] = 0.5  # lane 1 has an easy constant target
    net = StackedMLP(layers)
    settings = RpropSettings(max_epochs=400, tolerance=1e-3, window=5, min_epochs=10)
    report = fit(net, StackedRprop(net, settings), x, target, row_weight, settings)
    assert (report.epochs >= 10).all()
    assert report.epochs[1] < 100 and report.epochs[0] > report.epochs[1], report.epochs  # the easy lane stops first
    fixed = RpropSettings(max_epochs=25)
    report = fit(net, StackedRprop(net, fixed), x, target, row_weight, fixed)
    np.testing.assert_array_equal(report.epochs, [25, 25])  # tolerance 0: exactly max_epochs


def test_a_fit_past_its_deadline_stops_every_lane_after_min_epochs_and_one_without_runs_its_budget():
    layers = init_weights(ARCHITECTURES[39], np.random.default_rng(7), lanes=2)
    x, target, row_weight = regression_problem(2, [60, 60], seed=7)
    settings = RpropSettings(max_epochs=40, min_epochs=6)
    net = StackedMLP(layers)
    late = fit(net, StackedRprop(net, settings), x, target, row_weight, settings, deadline=time.monotonic() - 1.0)
    np.testing.assert_array_equal(late.epochs, [6, 6])
    net = StackedMLP(layers)
    ahead = fit(net, StackedRprop(net, settings), x, target, row_weight, settings, deadline=time.monotonic() + 60.0)
    np.testing.assert_array_equal(ahead.epochs, [40, 40])


def test_a_frozen_lane_does_not_change():
    layers = init_weights(ARCHITECTURES[121], np.random.default_rng(7), lanes=2)
    x, target, row_weight = regression_problem(2, [60, 60], seed=7)
    net = StackedMLP(layers)
    optimizer = StackedRprop(net, RpropSettings())
    active = torch.tensor([True, False])
    for _ in range(10):
        _, grads = net.loss_and_gradients(x, target, row_weight)
        optimizer.update(grads, active)
    after = net.numpy_layers()
    for (w, b), (w0, b0) in zip(after, layers):
        np.testing.assert_array_equal(w[1], w0[1])
        np.testing.assert_array_equal(b[1], b0[1])
        assert not np.array_equal(w[0], w0[0])
    # its Rprop state did not move either
    assert (flat(optimizer.steps)[1] == RpropSettings().initial_step).all() and (flat(optimizer.previous)[1] == 0).all()


@pytest.mark.parametrize("path", ["fused", "torch"])
def test_a_lane_fits_the_same_bit_for_bit_alone_and_beside_a_longer_lane_over_warm_started_fits(path):
    # lane B runs three times A's epochs: after A stops, B's Rprop steps must leave A's state (its sign
    # memory too) as it was, or A's next warm-started fit starts elsewhere (seeds then coupled runs)
    sizes = ARCHITECTURES[91]
    lane_a = init_weights(sizes, np.random.default_rng(8), lanes=1)
    lane_b = init_weights(sizes, np.random.default_rng(9), lanes=1)
    x_a, t_a, w_a = regression_problem(1, [70], seed=8)
    x_b, t_b, w_b = regression_problem(1, [120], seed=9)
    settings = RpropSettings(max_epochs=60)
    pad = 120 - 70
    x = torch.cat([torch.nn.functional.pad(x_a, (0, pad)), x_b])
    target = torch.cat([torch.nn.functional.pad(t_a, (0, pad)), t_b])
    weight = torch.cat([torch.nn.functional.pad(w_a, (0, pad)), w_b])
    with contextlib.nullcontext() if path == "fused" else fused.torch_path():
        alone = StackedMLP(lane_a)
        both = StackedMLP([(np.concatenate([wa, wb]), np.concatenate([ba, bb])) for (wa, ba), (wb, bb) in zip(lane_a, lane_b)])
        alone_rprop, both_rprop = StackedRprop(alone, settings), StackedRprop(both, settings)
        for _ in range(3):  # warm-started fits, as NFQ iterations run them
            fit(alone, alone_rprop, x_a, t_a, w_a, settings, np.array([20]))
            fit(both, both_rprop, x, target, weight, settings, np.array([20, 60]))

    assert not torch.equal(both.flat[1], alone.flat[0])
    if path == "torch":  # torch's sums over the padded row axis round differently in the last bit
        torch.testing.assert_close(both.flat[0], alone.flat[0], atol=1e-5, rtol=0)
        assert torch.equal(torch.sign(both_rprop.previous[0]), torch.sign(alone_rprop.previous[0]))
        return
    if fused.kernel() is None:
        pytest.skip("the fused kernel is not built here ('python -m learner.core.fused')")
    assert torch.equal(both.flat[0], alone.flat[0])
    assert torch.equal(both_rprop.previous[0], alone_rprop.previous[0])
    assert torch.equal(both_rprop.steps[0], alone_rprop.steps[0])


def test_set_lanes_and_reset_lanes_touch_only_those_lanes():
    sizes = ARCHITECTURES[61]
    layers = init_weights(sizes, np.random.default_rng(10), lanes=3)
    fresh = init_weights(sizes, np.random.default_rng(11), lanes=3)
    net = StackedMLP(layers)
    optimizer = StackedRprop(net, RpropSettings())
    x, target, row_weight = regression_problem(3, [40, 40, 40], seed=10)
    for _ in range(5):
        _, grads = net.loss_and_gradients(x, target, row_weight)
        optimizer.update(grads, torch.ones(3, dtype=torch.bool))
    trained = net.numpy_layers()
    net.set_lanes(np.array([1]), fresh)
    optimizer.reset_lanes(np.array([1]))
    for (w, b), (w_trained, _), (w_fresh, b_fresh) in zip(net.numpy_layers(), trained, fresh):
        np.testing.assert_array_equal(w[1], w_fresh[1])
        np.testing.assert_array_equal(b[1], b_fresh[1])
        np.testing.assert_array_equal(w[[0, 2]], w_trained[[0, 2]])
    steps, previous = flat(optimizer.steps), flat(optimizer.previous)
    assert (steps[1] == RpropSettings().initial_step).all() and (previous[1] == 0).all()
    assert not (steps[0] == RpropSettings().initial_step).all() and not (previous[0] == 0).all()


@pytest.mark.parametrize("lanes", [1, 2])
def test_a_network_taken_from_the_fit_does_not_change_as_the_fit_goes_on(lanes):
    """numpy_layers hands out copies: a network kept (the best so far, the one to publish) must not
    follow the live weights, whose last layer and biases transpose to arrays numpy calls contiguous."""
    layers = init_weights(ARCHITECTURES[91], np.random.default_rng(4), lanes=lanes)
    x, target, row_weight = regression_problem(lanes, [200] * lanes, seed=4)
    net = StackedMLP(layers)
    kept = net.numpy_layers()
    before = [(w.copy(), b.copy()) for w, b in kept]
    settings = RpropSettings(max_epochs=20)
    fit(net, StackedRprop(net, settings), x, target, row_weight, settings)
    for (w, b), (w0, b0) in zip(kept, before):
        np.testing.assert_array_equal(w, w0)
        np.testing.assert_array_equal(b, b0)
    assert any(not np.array_equal(w, w0) for (w, _), (w0, _) in zip(net.numpy_layers(), before))


def _warm_started_fits(decay: float, fits: int = 20) -> torch.Tensor:
    """``fits`` fits of one network in a row, Rprop state kept (as the online learner runs them), on a
    target of exact 0s and 1s that only infinite weights reach; its weights at the end."""
    x, _, row_weight = regression_problem(1, [200], seed=5)
    target = (x[:, 0] > 0).float()
    net = StackedMLP(init_weights(ARCHITECTURES[91], np.random.default_rng(5), lanes=1))
    settings = RpropSettings(max_epochs=150, weight_decay=decay)
    optimizer = StackedRprop(net, settings)
    for _ in range(fits):
        fit(net, optimizer, x, target, row_weight, settings)
    return net.flat


def test_weight_decay_keeps_a_saturating_fit_from_running_its_weights_off():
    plain, decayed = _warm_started_fits(0.0).abs().max(), _warm_started_fits(1e-6).abs().max()
    assert decayed < 30, decayed
    assert plain > 10 * decayed, (plain, decayed)


def test_weight_decay_adds_its_penalty_to_the_loss_a_fit_reports():
    layers = init_weights(ARCHITECTURES[61], np.random.default_rng(2), lanes=2)
    x, target, row_weight = regression_problem(2, [50, 40], seed=2)
    net = StackedMLP(layers)
    squared_error, _ = net.loss_and_gradients(x, target, row_weight)
    settings = RpropSettings(max_epochs=1, weight_decay=0.01)
    report = fit(net, StackedRprop(net, settings), x, target, row_weight, settings)
    expected = squared_error.numpy() + 0.005 * (net.flat.numpy().astype(np.float64) ** 2).sum(axis=1)
    np.testing.assert_allclose(report.loss, expected, rtol=1e-5)
