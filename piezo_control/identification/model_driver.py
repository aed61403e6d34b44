"""An identified model as a stage driver of the real-time loop, for judging gains on its clock.

:class:`PiecewiseModelStage` is :class:`~piezo_control.identification.model.ModelStage` with
one more step, :meth:`~PiecewiseModelStage.step_piecewise`: a sample interval in which the
command changes at given instants, each piece integrated as ``ModelStage.step`` integrates a
whole interval (the same discretisation, :func:`~piezo_control.identification.model.
discretise`, over the piece's length; the hysteresis along the piece's monotone path of the
stack voltage), so no switch is :meth:`~ModelStage.step` bit for bit. Switch instants are taken
on a grid of :data:`SWITCH_GRID_NS` (1 us, 1/400 of a period at 2.5 kHz): a piece ``j`` grid
steps long is the ``j``-th power of one step's exponential, one ``expm`` per model and amplifier
lag (cached), where ``discretise`` per piece would cost one each.

:func:`factory` makes the ``factory(values, clock) -> driver`` of the loop
(:mod:`piezo_control.realtime.driver`) for a model: the stage on the grid ``t0 + k T`` of the
loop's clock (``read()`` the position at the newest grid instant by then, ``write(v)`` taking
effect when written, a stage nobody writes to holding its command), as the ``sim`` driver puts
the simulator on it. Run by :func:`piezo_control.realtime.starvation.run` under an ideal clock
whose ticks come late by a timing model, it is what the model does under the real loop on that
host; on time (every write at its sample's instant) it is the tuner's lockstep
:func:`~piezo_control.identification.tuning.closed_loop`, bit for bit (test_tune_identified).
No rclpy, no simulator.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque

import numpy as np
from scipy.linalg import expm

from piezo_control.identification.model import Model, ModelStage, _h_branch, discretise

SWITCH_GRID_NS = 1000
_CACHE_SIZE = 64
_tables = OrderedDict()       # (model, tau) -> [exp(big j dt)] of discretise's augmented matrix


def _augmented(model: Model, tau: float) -> np.ndarray:
    """``discretise``'s augmented matrix (state, the constant input, ``exp(-s/tau)``) over one
    grid step ``SWITCH_GRID_NS``: the exponential of the piece ``j`` steps long is its j-th
    power (the augmented system is autonomous), one ``expm`` per model."""
    m, b, k = model.m, model.b, model.k
    big = np.zeros((4, 4))
    big[:2, :2] = [[0.0, 1.0], [-k / m, -b / m]]
    big[1, 2:] = 1.0 / m
    if tau > 0.0:
        big[3, 3] = -1.0 / tau
    return expm(big * (SWITCH_GRID_NS * 1e-9))


def _piece_matrices(model: Model, tau: float, length_ns: int) -> tuple:
    """``(Phi, G0, G1, exp(-length/tau))`` of a piece (``discretise`` over ``length_ns``)."""
    j, rem = divmod(length_ns, SWITCH_GRID_NS)
    if rem:                                   # a period off the grid: its own expm
        Phi, G0, G1 = discretise(model, length_ns * 1e-9, tau)
        e = np.zeros((2, 4))
        e[:, :2], e[:, 2], e[:, 3] = Phi, G0, G1
    else:
        key = (model, tau)
        table = _tables.get(key)
        if table is None:
            table = _tables[key] = [np.eye(4), _augmented(model, tau)]
            if len(_tables) > _CACHE_SIZE:
                _tables.popitem(last=False)
        while len(table) <= j:
            table.append(table[-1] @ table[1])
        e = table[j]
    G1 = e[:2, 3] if tau > 0.0 else np.zeros(2)
    return (e[:2, :2].tolist(), e[:2, 2].tolist(), G1.tolist(),
            math.exp(-length_ns * 1e-9 / tau) if tau > 0.0 else 0.0)


class PiecewiseModelStage(ModelStage):
    """``ModelStage`` with :meth:`step_piecewise` (module docstring)."""

    def _piece(self, length_ns: int, vq: float) -> None:
        """Integrate ``length_ns`` with the clamped command ``vq`` held (``ModelStage.step``'s
        arithmetic over a piece)."""
        mdl = self.model
        P, G0, G1, E = _piece_matrices(mdl, self._tau, length_ns)
        d = vq - self._u
        h0 = self._h
        h_inf = _h_branch(h0, d, mdl.a, mdl.beta, mdl.gamma)
        c0 = vq - h_inf - mdl.v_dc
        c1 = -(d - (h_inf - h0))
        x, v = self.x, self._v
        self.x = P[0][0] * x + P[0][1] * v + G0[0] * c0 + G1[0] * c1
        self._v = P[1][0] * x + P[1][1] * v + G0[1] * c0 + G1[1] * c1
        if self._tau > 0.0:
            u_next = vq - d * E
            self._h = _h_branch(h0, u_next - self._u, mdl.a, mdl.beta, mdl.gamma)
            self._u = u_next
        else:
            self._u, self._h = vq, h_inf

    def step_piecewise(self, v_start: float, switches=()) -> None:
        """Integrate one interval: ``v_start`` held until the first switch, then each
        ``(offset_ns, v)`` of ``switches`` from ``offset_ns`` after the interval's start on
        (increasing, in ``[0, period)``; rounded to :data:`SWITCH_GRID_NS`). No switch (or all
        at 0): :meth:`step` of the last command, exactly."""
        T = self.period_ns
        pieces, t, v = [], 0, v_start
        for off, nxt in switches:
            off = min(round(off / SWITCH_GRID_NS) * SWITCH_GRID_NS, T)
            if off > t:
                pieces.append((off - t, v))
                t = off
            v = nxt
        if not pieces:
            self.step(v)
            return
        if T > t:
            pieces.append((T - t, v))
        lo, hi = self.v_min, self.v_max
        for length, cmd in pieces:
            self._piece(length, min(max(cmd, lo), hi))
        self.t_ns += T


class ModelDriver:
    """A stage driver over a :class:`PiecewiseModelStage` on the loop's clock (module
    docstring)."""

    def __init__(self, model: Model, fs: float, tau: float, v_min: float, v_max: float, clock):
        self.stage = PiecewiseModelStage(model, fs, tau, v_min, v_max)
        self.args = (model, fs, tau, v_min, v_max)
        self.clock = clock
        self.limits = (v_min, v_max)
        self.t0_ns = 0
        self.applied = 0.0
        self._writes = deque()

    def start(self, now_ns: int) -> None:
        self.stage = PiecewiseModelStage(*self.args)
        self.t0_ns = int(now_ns)
        self.applied = 0.0
        self._writes.clear()

    def stop(self) -> None:
        return None

    def _advance(self, t_ns: int) -> None:
        stage, T, writes = self.stage, self.stage.period_ns, self._writes
        start = self.t0_ns + stage.t_ns
        while start + T <= t_ns:
            applied, switches = self.applied, []
            while writes and writes[0][0] < start + T:
                w, v = writes.popleft()
                if w <= start:
                    applied = v
                else:
                    switches.append((w - start, v))
            if switches:
                stage.step_piecewise(applied, switches)
                self.applied = switches[-1][1]
            else:
                stage.step(applied)
                self.applied = applied
            start += T

    def read(self) -> tuple:
        self._advance(self.clock.now_ns())
        return self.t0_ns + self.stage.t_ns, self.stage.measure()

    def write(self, v: float) -> None:
        if v - v != 0.0:
            raise ValueError(f"v={v!r}: must be finite")
        self._writes.append((self.clock.now_ns(), v))

    def true_position(self) -> float:
        return self.stage.x


def factory(model: Model, fs: float, tau: float = 0.0, v_min: float = -20.0,
            v_max: float = 120.0):
    """The loop's driver factory ``(values, clock) -> driver`` for ``model`` (values unused)."""
    def make(values, clock):
        return ModelDriver(model, fs, tau, v_min, v_max, clock)
    return make


__all__ = ["ModelDriver", "PiecewiseModelStage", "SWITCH_GRID_NS", "factory"]
