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
        self._even: int | None = BLOCK
        """While every wheel has drawn as often as every other (a simulator whose wheels all step every
        step): their common cursor, and ``_cursor`` is stale; else None."""

    def __len__(self) -> int:
        return len(self._keys)

    def _generator(self, wheel: int) -> np.random.Generator:
        if wheel not in self._generators:
            key = int(self._keys[wheel]) if wheel < len(self._keys) else wheel
            self._generators[wheel] = np.random.default_rng([self._root, key])
        return self._generators[wheel]

    def _refill(self, wheels: np.ndarray) -> None:
        for wheel in wheels:  # once every BLOCK draws per wheel
            self._normals[wheel] = self._generator(int(wheel)).standard_normal(BLOCK)

    def normal(self, index: np.ndarray) -> np.ndarray:
        """One standard normal for each wheel in ``index`` (distinct wheels)."""
        index = np.asarray(index, dtype=np.int64)
        if not len(self._cursor):  # the first draw: buffers for the keyed wheels, all empty
            self._grow(max(len(self._keys), int(index.max()) + 1 if index.size else 0))
        if self._even is not None and index.size == len(self._cursor):  # every wheel draws: one gather
            if self._even >= BLOCK:
                self._refill(range(len(self._cursor)))
                self._even = 0
            try:
                draws = self._normals[index, self._even]
            except IndexError:  # a wheel past the buffers: the general path grows them
                pass
            else:
                self._even += 1
                return draws
        return self._normal_each(index)

    def _grow(self, wheels: int) -> None:
        grow = wheels - len(self._cursor)
        if grow > 0:
            self._normals = np.vstack([self._normals, np.empty((grow, BLOCK))])
            self._cursor = np.r_[self._cursor, np.full(grow, BLOCK)]

    def _normal_each(self, index: np.ndarray) -> np.ndarray:
        if self._even is not None:  # from now on each wheel keeps its own cursor
            self._cursor[:] = self._even
            self._even = None
        self._grow(int(index.max()) + 1 if index.size else 0)
        at = self._cursor[index]
        if index.size and at.max() >= BLOCK:
            self._refill(index[at >= BLOCK])
            at = np.where(at >= BLOCK, 0, at)
        draws = self._normals.reshape(-1)[index * BLOCK + at]
        self._cursor[index] = at + 1
        return draws

    def uniform(self, index: np.ndarray, low: float, high: float) -> np.ndarray:
        """One uniform draw in [low, high) for each wheel in ``index``."""
        return np.array([self._generator(int(wheel)).uniform(low, high) for wheel in np.asarray(index, dtype=np.int64)])
