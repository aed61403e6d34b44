"""``sim``: the simulated stage as a stage driver of the real-time loop, on the loop's clock.

The stage (:class:`~piezo_sim.core.plant.Stage`, the plant node's model) advances on its own
grid in physical time (:class:`~piezo_sim.core.clocked.ClockedStage`, started at ``start``):
``read()`` at a tick is the sensor at the newest grid instant by then (what a DAQ's clocked A/D
holds), ``write(v)`` takes effect at the instant it is written (``last_write_ns``), and a loop
that stalls leaves the stage on its held voltage. Its parameters are the plant's (``piezo_sim.core.schema.PLANT``,
held on a ``piezo_plant`` parameter node beside the controller, so the same params file sets
them). It knows the truth: ``true_position()`` for the record, ``ground_truth()`` for
``~/ground_truth``. About 10 us per read (one sample of the stage) at 2.5 kHz.
"""

from __future__ import annotations

from piezo_sim.core.clocked import ClockedStage
from piezo_sim.core.plant import Stage
from piezo_sim.core.schema import GROUND_TRUTH_NAMES, PLANT, stage_from


class SimDriver:
    """The ``sim`` stage driver (see the module docstring); with several ``joints`` it is a
    :class:`SimAxes`."""

    SCHEMA = PLANT
    NODE_NAME = "piezo_plant"
    GROUND_TRUTH_NAMES = GROUND_TRUTH_NAMES

    def __new__(cls, values: dict | None = None, clock=None):
        if cls is SimDriver and len(PLANT.joints({**PLANT.defaults(), **(values or {})})) > 1:
            return SimAxes(values, clock)
        return super().__new__(cls)

    def __init__(self, values: dict, clock):
        self.values = PLANT.validate(dict(values))
        self.clock = clock
        self.stage = Stage(stage_from(self.values))
        self.clocked = None
        self._x_measured = 0.0
        self.last_write_ns = None     # the instant the last write took effect (loop clock)
        self._horizon_ns = round(self.values["course_horizon"] * 1e9)
        if self._horizon_ns > 0:      # a buffered output: it takes the loop's course
            self.write_course = self._write_course
        # ~/ground_truth: a snapshot every gt_every samples, made in the loop's thread
        self.gt_every = max(1, round(self.values["fs"] / self.values["ground_truth_publish_rate"]))
        self._gt = None

    @property
    def limits(self) -> tuple:
        p = self.stage.params
        return (p.amp_v_min, p.amp_v_max)

    def start(self, now_ns: int) -> None:
        self.stage.reset()
        self.clocked = ClockedStage(self.stage, now_ns)

    def stop(self) -> None:
        return None

    def read(self) -> tuple:
        c = self.clocked
        c.advance_to(self.clock.now_ns())
        self._x_measured = x = self.stage.measure()
        if self.stage.k % self.gt_every == 0:
            self._gt = (c.t_ns, self.stage.ground_truth_values(x))
        return c.t_ns, x

    def _write_course(self, v: float, rate: float) -> None:
        """``v`` now, then ``rate`` V/s until the next write (``course_horizon`` at most)."""
        if v - v != 0.0 or rate - rate != 0.0:
            raise ValueError(f"v={v!r}, rate={rate!r}: must be finite")
        self.last_write_ns = now = self.clock.now_ns()
        self.clocked.write(now, v, rate, self._horizon_ns)

    def write(self, v: float) -> None:
        if v - v != 0.0:
            raise ValueError(f"v={v!r}: must be finite")
        self.last_write_ns = now = self.clock.now_ns()
        self.clocked.write(now, v)

    def true_position(self) -> float:
        return self.stage.x

    def ground_truth_sample(self):
        """``(t_ns, values)`` of the newest snapshot of the plant's ``~/ground_truth``
        (``GROUND_TRUTH_NAMES``), or None before the first."""
        return self._gt


class PacedSimDriver(SimDriver):
    """``sim`` whose stage grid paces the loop, as a board's sample clock does in hardware-timed
    single point (``wait_sample``, :mod:`piezo_control.realtime.driver`): the wait sleeps to the
    stage's next grid instant on the loop's clock and returns it; a wake-up past further grid
    instants (a stall) returns the instant it waited for, and the next wait is for the grid
    instant after the wake-up. Under the ideal clock the loop runs as with ``sim``, bit for bit,
    stalls included (the tests' proof that the paced loop keeps its rules). Not an entry point."""

    def start(self, now_ns: int) -> None:
        super().start(now_ns)
        self._next_ns = int(now_ns)

    def wait_sample(self) -> int:
        due = self._next_ns
        self.clock.sleep_until(due)
        T = self.stage.period_ns
        self._next_ns = due + ((self.clock.now_ns() - due) // T + 1) * T
        return due


class SimAxes:
    """``sim`` with several joints: one :class:`SimDriver` per axis (the plant's values with that
    joint's ``axes.<joint>.*`` in place), a multi-channel driver (``joints``,
    :mod:`piezo_control.realtime.driver`): one read gives one instant and every axis's
    position, one write a voltage per axis, each taking effect at its instant. ``coupling``
    adds cross-talk: axis i's true position and its sensor's reading gain ``coupling[i][j]``
    times axis j's own true displacement (a flexure stage's kinematic cross-talk; the reading
    keeps its own axis's noise and quantisation). Without coupling every axis is the one-axis
    driver exactly. No ``~/ground_truth`` (the record's ``x_true`` has every axis)."""

    def __init__(self, values: dict, clock):
        self.values = PLANT.validate(dict(values))
        self.joints = PLANT.joints(self.values)
        self.clock = clock
        self.axes = [SimDriver({**{k: v for k, v in PLANT.values_for(self.values, j).items()
                                  if "." not in k}, "joints": (), "coupling": ()}, clock)
                     for j in self.joints]
        n = len(self.joints)
        c = self.values["coupling"]
        self.coupling = [[c[i * n + j] for j in range(n)] for i in range(n)] if c else None
        self._x = [0.0] * n
        self._true = [0.0] * n
        self.last_write_ns = None     # the instant the last write took effect (loop clock)
        if self.axes[0]._horizon_ns > 0:
            self.write_course = self._write_course

    @property
    def limits(self) -> tuple:
        lo = max(a.limits[0] for a in self.axes)
        hi = min(a.limits[1] for a in self.axes)
        return lo, hi

    def start(self, now_ns: int) -> None:
        for a in self.axes:
            a.start(now_ns)

    def stop(self) -> None:
        for a in self.axes:
            a.stop()

    def read(self) -> tuple:
        now = self.clock.now_ns()
        xs = self._x
        t_ns = 0
        for i, a in enumerate(self.axes):
            c = a.clocked
            c.advance_to(now)
            xs[i] = a.stage.measure()
            t_ns = c.t_ns
        if self.coupling is not None:
            own = [a.stage.x for a in self.axes]
            for i, row in enumerate(self.coupling):
                xs[i] += sum(row[j] * own[j] for j in range(len(own)))
        return t_ns, xs

    def _write_course(self, volts, rates) -> None:
        now = self.clock.now_ns()
        for i, (v, r) in enumerate(zip(volts, rates)):
            if v - v != 0.0 or r - r != 0.0:
                err = ValueError(f"v={v!r}, rate={r!r}: must be finite")
                err.channel = self.joints[i]
                raise err
        self.last_write_ns = now
        for a, v, r in zip(self.axes, volts, rates):
            a.clocked.write(now, v, r, a._horizon_ns)

    def write(self, volts) -> None:
        now = self.clock.now_ns()
        for i, v in enumerate(volts):
            if v - v != 0.0:       # none written: the loop's fault rules take every axis
                err = ValueError(f"v={v!r}: must be finite")
                err.channel = self.joints[i]
                raise err
        self.last_write_ns = now
        for a, v in zip(self.axes, volts):
            a.clocked.write(now, v)

    def true_position(self) -> list:
        own = [a.stage.x for a in self.axes]
        out = self._true
        for i, x in enumerate(own):
            out[i] = x
        if self.coupling is not None:
            for i, row in enumerate(self.coupling):
                out[i] += sum(row[j] * own[j] for j in range(len(own)))
        return out


__all__ = ["PacedSimDriver", "SimAxes", "SimDriver"]
