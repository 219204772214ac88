"""One random stream per wheel, so that what happens to a wheel never depends on its neighbours.

An environment steps many wheels at once, and only the live ones. One shared generator would hand
a wheel different draws depending on how many wheels run beside it and which of them are still
live: a seed's learning run would change with the seeds trained next to it, and a network's
figure with the networks evaluated beside it. Here wheel ``i`` draws from its own generator, seeded
by ``(seed, keys[i])``, in the order it asks; standard normals are drawn in blocks per wheel, so a
step of many wheels is one gather and no Python loop.

| method | draws for the wheels in ``index`` | used by |
|---|---|---|
| ``normal(index)`` | one standard normal each | the plant's encoder noise, every step |
| ``uniform(index, low, high)`` | one uniform each | the plant's chain slack, at a reset |

``keys`` default to the wheel numbers. Give wheels that should see the same noise the same key:
the evaluation keys a wheel by its start, so every network meets the same noise from that start.
"""

from __future__ import annotations

import numpy as np

BLOCK = 256
"""Standard normals drawn at once per wheel (a block costs one generator call)."""


class WheelNoise:
    """Per-wheel random streams for ``len(keys)`` wheels (more are added, keyed by their number, when
    a wheel past the end asks). A wheel's generator and buffer are made when it first draws: a
    noise-free plant of many slots pays nothing."""

    def __init__(self, seed: int | None = None, keys: np.ndarray | int = 1):
        keys = np.arange(keys) if np.ndim(keys) == 0 else np.asarray(keys)
        if keys.ndim != 1 or keys.size < 1 or not np.issubdtype(keys.dtype, np.integer) or (keys < 0).any():
            raise ValueError(f"WheelNoise: keys must be one or more integers >= 0, got {keys!r}")
        self._root = np.random.SeedSequence().entropy if seed is None else seed
        self._keys = keys.astype(np.int64)
        self._generators: dict[int, np.random.Generator] = {}
        self._normals = np.empty((0, BLOCK))
        self._cursor = np.empty(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self._keys)

    def _generator(self, wheel: int) -> np.random.Generator:
        if wheel not in self._generators:
            key = int(self._keys[wheel]) if wheel < len(self._keys) else wheel
            self._generators[wheel] = np.random.default_rng([self._root, key])
        return self._generators[wheel]

    def normal(self, index: np.ndarray) -> np.ndarray:
        """One standard normal for each wheel in ``index`` (distinct wheels)."""
        index = np.asarray(index, dtype=np.int64)
        needed = int(index.max()) + 1 if index.size else 0
        if needed > len(self._cursor):  # buffers for wheels not seen yet: empty, filled below
            grow = needed - len(self._cursor)
            self._normals = np.vstack([self._normals, np.empty((grow, BLOCK))])
            self._cursor = np.r_[self._cursor, np.full(grow, BLOCK)]
        for wheel in index[self._cursor[index] >= BLOCK]:  # once every BLOCK draws per wheel
            self._normals[wheel] = self._generator(int(wheel)).standard_normal(BLOCK)
            self._cursor[wheel] = 0
        draws = self._normals[index, self._cursor[index]]
        self._cursor[index] += 1
        return draws

    def uniform(self, index: np.ndarray, low: float, high: float) -> np.ndarray:
        """One uniform draw in [low, high) for each wheel in ``index``."""
        return np.array([self._generator(int(wheel)).uniform(low, high) for wheel in np.asarray(index, dtype=np.int64)])
