"""The fused C kernel (learner/core/fused.c) for StackedMLP: built by the set-up step, loaded with ctypes.

The kernel runs a full-batch loss-and-gradient pass (and a forward pass) block by block with
everything in L1, several times faster than the torch element-wise ops on one thread, and the
Rprop step in one call instead of a dozen small torch ops. ``python -m learner.core.fused`` (run by
``make setup``) compiles it with the system C compiler into a cache directory, keyed by a hash of
the source, the compiler, its flags and the CPU (``-march=native``), renamed into place atomically
so parallel processes never load a half-written library. Training never compiles: it loads the
library that matches, or (after one warning saying how to build it) keeps the torch path.

Environment:
- ``DCMOTOR_FUSED=0`` forces the torch path.
- ``DCMOTOR_CC`` names the C compiler (default ``gcc``).
- ``DCMOTOR_CACHE_DIR`` (else ``$XDG_CACHE_HOME/dcmotor-rl``, else ``~/.cache/dcmotor-rl``).

If no library was built for this source, compiler and CPU (no compiler, a failed build, set-up
skipped), ``kernel()`` warns once and returns None, and StackedMLP keeps its torch path: the same
fit, 5-7x slower (README: "The fit kernel").
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Iterator

import torch

SOURCE = Path(__file__).with_name("fused.c")
COMPILE_FLAGS = ("-O3", "-march=native", "-fPIC", "-std=gnu11", "-Wall")
MAX_WIDTH = 32
MAX_LAYERS = 4
MAX_PARAMETERS = 1536
COMPILE_TIMEOUT_S = 120.0


class FusedUnavailable(RuntimeError):
    """The kernel could not be built or loaded (the message says why)."""


def cache_dir() -> Path:
    if os.environ.get("DCMOTOR_CACHE_DIR"):
        return Path(os.environ["DCMOTOR_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dcmotor-rl"


def _cpu_signature() -> str:
    """What -march=native depends on: the machine and, on Linux, the CPU's feature flags."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return platform.machine() + line
    except OSError:
        pass
    return platform.machine() + platform.processor()


def _run(command: list[str]) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(command, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as error:
        raise FusedUnavailable(f"running {command[0]!r} failed: {error}") from error


def library_path(compiler: str, directory: Path, source: Path = SOURCE) -> Path:
    """Where the library of ``source`` for this compiler and CPU is (or would be) built."""
    if shutil.which(compiler) is None:
        raise FusedUnavailable(f"C compiler {compiler!r} not found (set DCMOTOR_CC)")
    version = _run([compiler, "--version"]).stdout
    key = hashlib.sha256("\0".join([source.read_text(), compiler, version, *COMPILE_FLAGS, _cpu_signature()])
                         .encode()).hexdigest()[:16]
    return directory / f"{source.stem}-{key}.so"


def build(compiler: str, directory: Path, source: Path = SOURCE) -> Path:
    """The shared library of ``source`` for this compiler and CPU, compiled into ``directory`` unless cached."""
    library = library_path(compiler, directory, source)
    if library.exists():
        return library
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as scratch:
        partial = Path(scratch) / library.name
        # no -ffast-math anywhere: linking it would switch the process to flush-to-zero
        done = _run([compiler, *COMPILE_FLAGS, "-shared", "-o", str(partial), str(source)])
        if done.returncode != 0:
            raise FusedUnavailable(f"{compiler} failed on {source}:\n{done.stderr.strip()}")
        os.replace(partial, library)  # atomic: a parallel build of the same key just wins or loses
    return library


class Shape:
    """A network's layer sizes (fan_in, ..., 1) in the form the entry points take, made once per network."""

    def __init__(self, sizes: tuple[int, ...]):
        self.sizes = tuple(sizes)
        self.widths = (ctypes.c_int * len(sizes))(*sizes)
        self.layers = len(sizes) - 1
        self.fan_in = sizes[0]
        self.parameters = sum(out * (fan_in + 1) for fan_in, out in zip(sizes[:-1], sizes[1:]))

    @staticmethod
    def of(sizes: tuple[int, ...]) -> Shape | None:
        """The shape, or None if the kernel cannot run these layer sizes."""
        if not (2 <= len(sizes) <= MAX_LAYERS + 1 and all(1 <= s <= MAX_WIDTH for s in sizes) and sizes[-1] == 1):
            return None
        shape = Shape(sizes)
        return shape if shape.parameters <= MAX_PARAMETERS else None


class Kernel:
    """ctypes entry points of the compiled library, with their argument types set once.

    The C code trusts its shapes, so every call checks them first (a mismatch would read out of
    bounds); the checks and the call cost a few microseconds.
    """

    def __init__(self, library: Path):
        lib = ctypes.CDLL(str(library))
        p, i, n = ctypes.c_void_p, ctypes.c_int, ctypes.c_long
        self._loss_grad = lib.fused_loss_grad
        self._loss_grad.argtypes = [i, n, i, p, p, n, n, p, n, p, n, p, n, p, p]
        self._loss_grad.restype = i
        self._forward = lib.fused_forward
        self._forward.argtypes = [i, n, i, p, p, n, n, p, n, p]
        self._forward.restype = i
        self._rprop = lib.fused_rprop
        f = ctypes.c_float
        self._rprop.argtypes = [i, i, p, p, p, p, p, f, f, f, f]
        self._rprop.restype = None
        self.block_rows = int(lib.fused_block_rows())
        """Rows per block of this build (LANE x VECTORS in fused.c: the vector width follows the CPU)."""
        self._library = lib  # keeps the handle alive

    def loss_and_gradients(self, shape: Shape, flat: torch.Tensor, x: torch.Tensor, target: torch.Tensor,
                           row_weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(lanes,) weighted squared error and its (lanes, parameters) gradient, laid out like ``flat``."""
        x, target, row_weight = _unit_row_stride(x), _unit_row_stride(target), _unit_row_stride(row_weight)
        lanes, rows = _check(shape, flat, x)
        if target.shape != (lanes, rows) or row_weight.shape != (lanes, rows):
            raise ValueError(f"target {tuple(target.shape)} and row_weight {tuple(row_weight.shape)} must both be "
                             f"(lanes={lanes}, rows={rows}) like x")
        loss = torch.empty(lanes)
        grad = torch.empty(lanes, shape.parameters)
        x_stride = x.stride()
        status = self._loss_grad(lanes, rows, shape.layers, shape.widths, x.data_ptr(), x_stride[0], x_stride[1],
                                 target.data_ptr(), target.stride(0), row_weight.data_ptr(), row_weight.stride(0),
                                 flat.data_ptr(), shape.parameters, loss.data_ptr(), grad.data_ptr())
        if status:
            raise RuntimeError(f"fused_loss_grad rejected layer sizes {shape.sizes} (code {status})")
        return loss, grad

    def forward(self, shape: Shape, flat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(lanes, fan_in, rows) -> (lanes, rows) outputs."""
        x = _unit_row_stride(x)
        lanes, rows = _check(shape, flat, x)
        out = torch.empty(lanes, rows)
        x_stride = x.stride()
        status = self._forward(lanes, rows, shape.layers, shape.widths, x.data_ptr(), x_stride[0], x_stride[1],
                               flat.data_ptr(), shape.parameters, out.data_ptr())
        if status:
            raise RuntimeError(f"fused_forward rejected layer sizes {shape.sizes} (code {status})")
        return out

    def rprop(self, flat: torch.Tensor, steps: torch.Tensor, previous: torch.Tensor, grad: torch.Tensor,
              active: torch.Tensor, eta_plus: float, eta_minus: float, min_step: float, max_step: float) -> None:
        """StackedRprop.update in one call: ``flat``, ``steps`` and ``previous`` are updated in place."""
        lanes, parameters = flat.shape
        for name, tensor in (("flat", flat), ("steps", steps), ("previous", previous), ("grad", grad)):
            if tensor.dtype is not torch.float32 or not tensor.is_contiguous() or tensor.shape != flat.shape:
                raise ValueError(f"{name} must be contiguous float32 {tuple(flat.shape)}; got "
                                 f"{tensor.dtype} {tuple(tensor.shape)}")
        if active.dtype is not torch.bool or not active.is_contiguous() or active.shape != (lanes,):
            raise ValueError(f"active must be a contiguous bool ({lanes},) tensor; got {active.dtype} {tuple(active.shape)}")
        self._rprop(lanes, parameters, grad.data_ptr(), active.data_ptr(), previous.data_ptr(), steps.data_ptr(),
                    flat.data_ptr(), eta_plus, eta_minus, min_step, max_step)


def _check(shape: Shape, flat: torch.Tensor, x: torch.Tensor) -> tuple[int, int]:
    """(lanes, rows) of x, after checking x and the flat parameters against the network's shape."""
    if flat.dtype is not torch.float32 or not flat.is_contiguous() or flat.shape[1:] != (shape.parameters,):
        raise ValueError(f"flat parameters must be contiguous float32 (lanes, {shape.parameters}); got "
                         f"{flat.dtype} {tuple(flat.shape)}")
    if x.shape[:2] != (flat.shape[0], shape.fan_in) or x.dim() != 3:
        raise ValueError(f"x must be (lanes={flat.shape[0]}, fan_in={shape.fan_in}, rows); got {tuple(x.shape)}")
    return flat.shape[0], x.shape[2]


def _unit_row_stride(tensor: torch.Tensor) -> torch.Tensor:
    """float32 on the CPU with unit stride along rows (views of a larger buffer pass through uncopied)."""
    if tensor.dtype is not torch.float32 or not tensor.is_cpu or (not tensor.is_contiguous() and tensor.stride(-1) != 1):
        tensor = tensor.to(device="cpu", dtype=torch.float32).contiguous()
    return tensor


_switched_off = 0  # depth of ``torch_path()`` blocks


def kernel() -> Kernel | None:
    """The process's kernel, built on first use; None (after one warning) if it cannot be built."""
    return None if _switched_off else _load()


@functools.cache
def _load() -> Kernel | None:
    if os.environ.get("DCMOTOR_FUSED", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    compiler = os.environ.get("DCMOTOR_CC") or "gcc"
    try:
        library = library_path(compiler, cache_dir())
        if not library.exists():
            raise FusedUnavailable(f"not built for {compiler!r} on this CPU (run 'python -m learner.core.fused'; "
                                   "'make setup' does)")
        return Kernel(library)
    except (FusedUnavailable, OSError) as error:
        warnings.warn(f"fused NFQ kernel unavailable, using the slower torch path: {error}", RuntimeWarning,
                      stacklevel=3)
        return None


def reset() -> None:
    """Forget the cached kernel (the environment is read again on next use)."""
    _load.cache_clear()


@contextlib.contextmanager
def torch_path() -> Iterator[None]:
    """Within the block StackedMLP uses its torch code (to compare the two in one process)."""
    global _switched_off
    _switched_off += 1
    try:
        yield
    finally:
        _switched_off -= 1


def main() -> int:
    """Build the kernel for this machine (``make setup`` runs this); exit status 1 if it cannot."""
    compiler = os.environ.get("DCMOTOR_CC") or "gcc"
    try:
        library = build(compiler, cache_dir())
        Kernel(library)
    except (FusedUnavailable, OSError) as error:
        print(f"fused NFQ kernel not built ({error}); training will use the torch path, 5-7x slower")
        return 1
    print(f"fused NFQ kernel: {library}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
