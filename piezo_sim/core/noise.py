"""Band-limited disturbance noise of the stage: a seeded AR(1) stream made in blocks.

Sample ``k`` always gets the ``k``-th value, so the sequence depends only on the seed and
``k``; an old block asked for again is regenerated identically from the seed. No rclpy.
"""

from __future__ import annotations

import math

import numpy as np


class ARNoise:
    """Band-limited disturbance noise: AR(1) at the sample instants, seeded, made in blocks.

    ``block(b)`` holds ``n_{bB} .. n_{bB+B}`` (B+1 values: the last period needs its end point).
    Older blocks are regenerated from the seed when asked for (only the ODE reference does).
    """

    def __init__(self, seed_seq, std: float, alpha: float, size: int):
        self._ss = seed_seq
        self._std = std
        self._alpha = alpha
        self._gain = std * math.sqrt(max(0.0, 1.0 - alpha * alpha))
        self._size = size
        self._cache = {}
        self._gen, self._n, self._next = self._fresh()

    def _fresh(self):
        gen = np.random.Generator(np.random.PCG64(self._ss))
        return gen, self._std * float(gen.standard_normal()), 0

    def _make(self, gen, n):
        xi = (self._gain * gen.standard_normal(self._size)).tolist()
        out = [n]
        alpha = self._alpha
        for e in xi:
            n = alpha * n + e
            out.append(n)
        return out, n

    def block(self, b: int) -> list:
        got = self._cache.get(b)
        if got is not None:
            return got
        if b < self._next:  # an old block: replay the stream from the seed
            gen, n, i = self._fresh()
            while True:
                out, n = self._make(gen, n)
                if i == b:
                    return out
                i += 1
        while self._next <= b:
            out, self._n = self._make(self._gen, self._n)
            self._cache[self._next] = out
            self._next += 1
            if len(self._cache) > 3:
                del self._cache[min(self._cache)]
        return self._cache[b]


__all__ = ["ARNoise"]
