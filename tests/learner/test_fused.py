"""The fused C kernel: loss, gradient and forward against float64 autograd, the torch fallback, the build."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest
import torch

from learner.core import fused
from learner.core.fit import RpropSettings, StackedMLP, StackedRprop
from learner.core.network import ARCHITECTURES, init_weights
from tests.autograd_reference import autograd_reference

torch.set_num_threads(1)
SIZES = sorted(ARCHITECTURES)


@pytest.fixture(autouse=True)
def fresh_kernel_choice():
    """Each test decides afresh whether the kernel is used (the choice is cached per process)."""
    fused.reset()
    yield
    fused.reset()


@pytest.fixture
def kernel() -> fused.Kernel:
    if shutil.which("gcc") is None:
        pytest.skip("no gcc on this machine: the fused kernel cannot be built (the torch path is used)")
    fused.build("gcc", fused.cache_dir())  # what the set-up step does; training itself never compiles
    built = fused.kernel()
    assert built is not None, "gcc is installed but the fused kernel did not build"
    return built


def problem(parameters: int | tuple[int, ...], rows: list[int], seed: int, width: int | None = None):
    """Networks (a paper size or layer sizes; weights scaled away from the sigmoids' linear middle)
    and a padded regression set."""
    lanes = len(rows)
    rng = np.random.default_rng(seed)
    sizes = ARCHITECTURES[parameters] if isinstance(parameters, int) else parameters
    layers = [(3 * w, 3 * b) for w, b in init_weights(sizes, rng, lanes)]
    width = width or max(rows)
    x = rng.uniform(-1, 1, (lanes, 4, width)).astype(np.float32)
    target = rng.uniform(0, 1, (lanes, width)).astype(np.float32)
    weight = np.zeros((lanes, width), np.float32)
    for lane, count in enumerate(rows):
        weight[lane, :count] = rng.uniform(0.5, 1.5, count) / count
    return layers, torch.from_numpy(x), torch.from_numpy(target), torch.from_numpy(weight)


def reference(layers, x, target, row_weight):
    """Outputs, loss and flat gradient through float64 autograd."""
    out, loss, grads = autograd_reference(layers, x, target, row_weight)
    return out, loss, torch.cat([g.flatten(1) for g in grads], dim=1)


def assert_matches(loss, grad, expected_loss, expected_grad, rtol=2e-5):
    np.testing.assert_allclose(loss.numpy(), expected_loss.numpy(), rtol=rtol)
    # each entry to within rtol of its lane's largest one: entries near zero carry only rounding noise
    scale = expected_grad.abs().amax(dim=1, keepdim=True).numpy()
    np.testing.assert_allclose(grad.numpy() / scale, expected_grad.numpy() / scale, rtol=0, atol=rtol)


@pytest.mark.parametrize("parameters", SIZES)
def test_loss_and_gradient_match_autograd(kernel, parameters):
    # lanes with padding, a row count off the block size, and one lane shorter than a block
    layers, x, target, weight = problem(parameters, [3 * kernel.block_rows + 17, 2 * kernel.block_rows, 9], seed=parameters)
    net = StackedMLP(layers)
    loss, grad = net.loss_and_gradients(x, target, weight)
    _, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert loss.dtype == grad.dtype == torch.float32 and grad.shape == (3, parameters)
    assert_matches(loss, grad, expected_loss, expected_grad)


@pytest.mark.parametrize("sizes", [(4, 6, 1), (4, 3, 7, 5, 1), (3, 16, 2, 1)])
def test_other_layer_sizes_take_the_generic_code(kernel, sizes):
    layers, x, target, weight = problem(sizes, [kernel.block_rows + 7, 20], seed=len(sizes))
    x = x[:, :sizes[0]]
    net = StackedMLP(layers)
    loss, grad = net.loss_and_gradients(x, target, weight)
    expected_out, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert_matches(loss, grad, expected_loss, expected_grad)
    np.testing.assert_allclose(net.forward(x).numpy(), expected_out.numpy(), rtol=1e-6, atol=1e-7)


def test_sizes_beyond_the_kernel_stay_on_the_torch_path(kernel):
    layers, x, target, weight = problem((4, fused.MAX_WIDTH + 1, 1), [30], seed=1)
    net = StackedMLP(layers)
    assert fused.Shape.of(net.sizes) is None
    _, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert_matches(*net.loss_and_gradients(x, target, weight), expected_loss, expected_grad, rtol=1e-4)


@pytest.mark.parametrize("blocks, extra", [(0, 1), (0, 5), (1, -1), (1, 0), (1, 1)])
def test_fewer_rows_than_a_block(kernel, blocks, extra):
    rows = blocks * kernel.block_rows + extra
    layers, x, target, weight = problem(91, [rows, max(rows - 3, 1)], seed=rows)
    loss, grad = StackedMLP(layers).loss_and_gradients(x, target, weight)
    _, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert_matches(loss, grad, expected_loss, expected_grad)


def test_long_sums_keep_float64_accuracy(kernel):
    # float64 totals leave only the final rounding to float32 (<= 6e-8 relative); float32 partial
    # sums all the way through would be off by ~2e-7 here (torch's float32 path: ~3e-7)
    layers, x, target, weight = problem(171, [40_000, 25_000], seed=3)
    loss, grad = StackedMLP(layers).loss_and_gradients(x, target, weight)
    _, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert_matches(loss, grad, expected_loss, expected_grad, rtol=1e-7)


def test_padding_rows_are_ignored_whatever_they_hold(kernel):
    layers, x, target, weight = problem(61, [100, 100], seed=4, width=3 * kernel.block_rows + 5)
    junk_x, junk_target = x.clone(), target.clone()
    junk_x[:, :, 100:] = 1e3
    junk_target[:, 100:] = -7.0
    net = StackedMLP(layers)
    clean = net.loss_and_gradients(x, target, weight)
    junk = net.loss_and_gradients(junk_x, junk_target, weight)
    torch.testing.assert_close(junk, clean, rtol=0, atol=0)


def test_views_of_a_larger_buffer_give_the_same_answer(kernel):
    """nfq.py hands over (lanes, 4, capacity)[..., :used] views: no copy, same result."""
    layers, x, target, weight = problem(121, [150, 130], seed=5, width=200)
    net = StackedMLP(layers)
    views = (x[..., :150], target[:, :150], weight[:, :150])
    assert not views[0].is_contiguous()
    contiguous = [v.contiguous() for v in views]
    torch.testing.assert_close(net.loss_and_gradients(*views), net.loss_and_gradients(*contiguous), rtol=0, atol=0)
    torch.testing.assert_close(net.forward(views[0]), net.forward(contiguous[0]), rtol=0, atol=0)


@pytest.mark.parametrize("parameters", SIZES)
def test_forward_matches_float64(kernel, parameters):
    layers, x, target, weight = problem(parameters, [2 * kernel.block_rows + 3, 40], seed=parameters + 1)
    x[0, :, :10] *= 200  # saturated sigmoids at both ends
    out = StackedMLP(layers).forward(x)
    expected, _, _ = reference(layers, x, target, weight)
    assert out.dtype == torch.float32 and out.shape == x.shape[::2]
    np.testing.assert_allclose(out.numpy(), expected.numpy(), rtol=1e-6, atol=1e-7)


def test_switching_the_kernel_off_uses_the_torch_path(kernel, monkeypatch):
    layers, x, target, weight = problem(91, [kernel.block_rows + 30, 50], seed=6)
    net = StackedMLP(layers)
    fused_loss, fused_grad = net.loss_and_gradients(x, target, weight)
    fused_out = net.forward(x)
    monkeypatch.setenv("DCMOTOR_FUSED", "0")
    fused.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # switched off on purpose: no warning
        assert fused.kernel() is None
        torch_loss, torch_grad = net.loss_and_gradients(x, target, weight)
    _, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert_matches(torch_loss, torch_grad, expected_loss, expected_grad, rtol=1e-4)
    assert_matches(fused_loss, fused_grad, torch_loss.double(), torch_grad.double(), rtol=1e-4)
    np.testing.assert_allclose(net.forward(x).numpy(), fused_out.numpy(), rtol=1e-6, atol=1e-7)


def test_rprop_step_is_bitwise_the_torch_one(kernel):
    layers, _, _, _ = problem(61, [1, 1, 1], seed=10)
    settings = RpropSettings(min_step=0.008, max_step=0.03)  # both clamps engage
    nets = [StackedMLP(layers), StackedMLP(layers)]
    optimizers = [StackedRprop(net, settings) for net in nets]
    rng = np.random.default_rng(10)
    for _ in range(15):
        grad = torch.from_numpy(rng.normal(size=(3, 61)).astype(np.float32))  # sign changes...
        grad[:, :10] = grad[:, :10].abs()  # ...and runs of one sign
        grad[:, 10:14] = 0.0
        active = torch.from_numpy(rng.random(3) < 0.7)
        optimizers[0].update(grad, active)
        with fused.torch_path():
            optimizers[1].update(grad, active)
    fast, reference_path = optimizers
    assert torch.equal(nets[0].flat, nets[1].flat) and not torch.equal(nets[0].flat, StackedMLP(layers).flat)
    assert torch.equal(fast.steps, reference_path.steps) and torch.equal(fast.previous, reference_path.previous)
    steps = fast.steps.numpy()
    assert (steps == np.float32(settings.min_step)).any() and (steps == np.float32(settings.max_step)).any()


def test_torch_path_block_switches_the_kernel_off_inside_only(kernel):
    layers, x, target, weight = problem(171, [kernel.block_rows * 2 + 9], seed=9)
    net = StackedMLP(layers)
    with fused.torch_path():
        assert fused.kernel() is None
        torch_loss, torch_grad = net.loss_and_gradients(x, target, weight)
    assert fused.kernel() is kernel
    loss, grad = net.loss_and_gradients(x, target, weight)
    assert not torch.equal(grad, torch_grad)  # two different computations...
    assert_matches(loss, grad, torch_loss.double(), torch_grad.double(), rtol=1e-4)  # ...of the same thing


@pytest.mark.parametrize("compiler", ["/nonexistent/bin/cc", "false"])
def test_a_failed_build_warns_once_and_falls_back(compiler, monkeypatch, tmp_path):
    monkeypatch.setenv("DCMOTOR_CC", compiler)
    monkeypatch.setenv("DCMOTOR_CACHE_DIR", str(tmp_path / "cache"))
    layers, x, target, weight = problem(61, [70, 40], seed=7)
    net = StackedMLP(layers)
    with pytest.warns(RuntimeWarning, match="torch path") as caught:
        loss, grad = net.loss_and_gradients(x, target, weight)
        net.loss_and_gradients(x, target, weight)
        net.forward(x)
    assert len(caught) == 1 and compiler.split("/")[-1] in str(caught[0].message)
    _, expected_loss, expected_grad = reference(layers, x, target, weight)
    assert_matches(loss, grad, expected_loss, expected_grad, rtol=1e-4)
    assert not any(tmp_path.glob("cache/*.so"))


def test_the_build_is_cached_keyed_by_source_and_leaves_no_partial_files(kernel, tmp_path):
    source = tmp_path / "tiny.c"
    source.write_text("int answer(void) { return 42; }\n")  # the real kernel takes seconds to compile
    library = fused.build("gcc", tmp_path / "cache", source)
    built_at = library.stat().st_mtime_ns
    assert fused.build("gcc", tmp_path / "cache", source) == library and library.stat().st_mtime_ns == built_at
    source.write_text("int answer(void) { return 43; }\n")
    rebuilt = fused.build("gcc", tmp_path / "cache", source)
    assert rebuilt != library
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == sorted([library.name, rebuilt.name])
    source.write_text("int answer(void) { return }\n")
    with pytest.raises(fused.FusedUnavailable, match="tiny.c"):
        fused.build("gcc", tmp_path / "cache", source)
    assert len(list((tmp_path / "cache").iterdir())) == 2  # nothing left of the failed build


def test_loading_the_kernel_keeps_denormals(kernel):
    # a library linked with -ffast-math would set flush-to-zero for the whole process
    tiny = np.array([1e-39], np.float32)
    assert tiny[0] * np.float32(0.5) > 0
    assert torch.tensor([1e-39]).mul(0.5).item() > 0


def test_mismatched_shapes_are_refused(kernel):
    layers, x, target, weight = problem(39, [30, 30], seed=8)
    net = StackedMLP(layers)
    with pytest.raises(ValueError, match="row_weight"):
        net.loss_and_gradients(x, target, weight[:, :20])
    with pytest.raises(ValueError, match="fan_in=4"):
        net.forward(x[:, :3])
    with pytest.raises(ValueError, match="lanes=2"):
        net.forward(x[:1])


def test_training_never_compiles_the_kernel(monkeypatch, tmp_path):
    if shutil.which("gcc") is None:
        pytest.skip("no gcc on this machine")
    monkeypatch.setenv("DCMOTOR_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.warns(RuntimeWarning, match="not built.*python -m learner.core.fused"):
        assert fused.kernel() is None
    assert not any(tmp_path.glob("cache/*.so"))
    assert fused.main() == 0  # the set-up step
    fused.reset()
    assert fused.kernel() is not None and len(list(tmp_path.glob("cache/*.so"))) == 1


def test_the_block_follows_the_cpus_vector_width(kernel):
    """-march=native picks the vector width: 16 floats with AVX-512, 8 with AVX, else 4; 4 vectors a block."""
    try:
        flags = set(next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split())
    except (OSError, StopIteration):
        pytest.skip("no /proc/cpuinfo flags on this system")
    lane = 16 if "avx512f" in flags else 8 if "avx" in flags else 4
    assert kernel.block_rows == 4 * lane
