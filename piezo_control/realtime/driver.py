"""The stage driver contract (the hardware interface of the real-time loop) and driver loading.

A stage driver is what a lab writes for its DAQ, as a ros2_control hardware component: the loop
(:mod:`piezo_control.realtime.loop`) calls, from its one thread,

* ``start(now_ns)`` once before the first tick, ``stop()`` once after the last (after which the
  loop has written the safe voltage);
* ``read() -> (t_ns, x)``: the newest position sample, metres, and the instant it was sampled,
  in nanoseconds on the loop's clock (``time.monotonic_ns`` in real time). The same ``t_ns`` as
  the previous read means no new sample;
* ``write(v)``: volts, applied at once (a finite number within ``limits``, always);
* ``limits``: ``(v_min, v_max)`` the amplifier takes; the controller's limits must lie within.

A driver of several channels (a multi-axis stage, one DAQ task for X, Y and Z, as a
ros2_control ``SystemInterface`` with several joints) says so with

* ``joints``: the names of its channels, in its own order; the controller's ``joints`` must be
  the same names (in any order: the loop maps them);
* ``read() -> (t_ns, positions)``: one instant and a position per channel, in that order;
* ``write(volts)``: a voltage per channel, in that order, in one call;
* ``true_position() -> positions`` (optional) likewise.

A one-channel driver (no ``joints``) drives the controller's one joint, whatever its name.

A driver whose output can keep moving while the loop is late (a buffered, hardware-timed
output: samples written ahead) may offer ``write_course(v, rate)`` (several channels:
``(volts, rates)``): ``v`` now, then ``rate`` V/s until the next write. The loop then calls it in
place of ``write`` with the law's course (the nominal stage's voltage for the reference's
motion, ``ControlCycle.course_rate``), so a stalled loop leaves the stage on its course rather
than on its last voltage. On time, the next write comes before the course is used.

Any exception of ``read``/``write`` puts every joint in the safe state (the output ramps to
``safe_voltage``, ERROR on ``/diagnostics``; an exception with a ``channel`` attribute is named
by it); a non-finite position is that channel's missing sample (its hold, then the safe state of
every joint). The loop keeps reading and leaves the safe state bumplessly once samples are good
again. A driver may also offer
``ground_truth() -> list`` (a simulator's true signals, named by ``GROUND_TRUTH_NAMES``) and
``true_position() -> float`` (the true position at the last read, for the record), and
``last_write_ns`` (the instant, on the loop's clock, the last ``write`` took effect: what an
identification models each command from; without it, the middle of the ``write`` call), and
``log``: an attribute the loop replaces by its own ``log(level, text)`` (queued, written by the
ROS side), for what a driver has to say once (which mode it runs in).

**A driver may pace the loop** (a board's hardware-timed single point, where a blocking
one-sample read returns at the board's next sample clock): it then offers
``wait_sample() -> t_ns``, which returns once its next sample is taken, with the instant, on the
loop's clock, of the sample clock it waited for. The loop calls it in place of its own sleep and
takes that instant as the tick's deadline; everything else is as above: the ``read()`` that
follows returns the sample the wait took, and a wait that returns more than a period after
its instant (the loop missed a sample clock) is a late tick as any other: counted, the whole
periods it slept through skipped, the grid the driver's clock. ``wait_sample`` never raises
(an error of the wait is raised by the ``read()`` after it, so the loop's fault rules apply)
and keeps the pace when its clock fails (it then sleeps to the instant it returns). Without
``wait_sample`` (or with it ``None``) the loop's clock paces the loop.

Drivers are found by name in the Python entry-point group :data:`GROUP` (``setup.py``:
``entry_points={"piezo_control.stage_drivers": ["my_daq = my_lab.daq:Driver"]}``). The entry
point is a factory ``factory(values, clock) -> driver``; ``factory.SCHEMA`` (optional, a
:class:`piezo_control.core.params.Schema`) declares the driver's parameters, which the node
holds on a parameter node named ``factory.NODE_NAME`` (default: the driver's name) beside the
controller, so they come from the same params file. No rclpy.
"""

from __future__ import annotations

from importlib.metadata import entry_points

GROUP = "piezo_control.stage_drivers"


class DriverError(RuntimeError):
    """A stage driver cannot be found, built or started (one line, the node exits 2)."""


def available() -> list:
    """The names of the installed stage drivers."""
    return sorted(ep.name for ep in entry_points(group=GROUP))


def load(name: str):
    """The factory of the stage driver ``name`` (an entry point of :data:`GROUP`)."""
    found = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not found:
        raise DriverError(f"no stage driver named {name!r} (entry-point group {GROUP!r}; "
                          f"installed: {', '.join(available()) or 'none'})")
    try:
        return found[0].load()
    except Exception as exc:   # a lab's module that fails to import: say which, in one line
        raise DriverError(f"stage driver {name!r} ({found[0].value}) failed to load: "
                          f"{type(exc).__name__}: {exc}") from None


def check_limits(driver, v_min: float, v_max: float, joint: str | None = None) -> None:
    """The controller's output range must lie within what the driver's amplifier takes
    (``joint``: that joint's own range, ``gains.<joint>.v_min``/``v_max``)."""
    lo, hi = driver.limits
    if not (lo <= v_min and v_max <= hi):
        names = (f"range for joint {joint!r}, [gains.{joint}.v_min, gains.{joint}.v_max],"
                 if joint else "range [v_min, v_max]")
        raise DriverError(f"the controller's {names} = [{v_min:g}, {v_max:g}] V is "
                          f"not within the stage driver's limits [{lo:g}, {hi:g}] V")


def check_joint_limits(driver, values) -> None:
    """:func:`check_limits` for every joint of the controller's parameters ``values``."""
    from piezo_control.core.schemas import CONTROLLER
    joints = CONTROLLER.joints(values)
    for j in joints:
        w = CONTROLLER.values_for(values, j)
        check_limits(driver, w["v_min"], w["v_max"], j if len(joints) > 1 else None)


NAN = float("nan")


class Channels:
    """A driver's channels as the loop takes them: ``read() -> (t_ns, xs)`` and ``write(vs)``
    with ``xs``/``vs`` in the order of the controller's ``joints`` (one list, reused tick after
    tick), whatever the driver's own order and whether it has one channel or several;
    :class:`DriverError` if its channels are not the controller's joints."""

    def __init__(self, driver, joints):
        self.driver = driver
        n = len(joints)
        self.nan = [NAN] * n
        self._xs = [NAN] * n          # the positions read
        self._xt = [NAN] * n          # the true ones
        own = getattr(driver, "joints", None)
        truth = getattr(driver, "true_position", None)
        course = getattr(driver, "write_course", None)
        self.takes_course = course is not None
        if own is None:
            if n != 1:
                raise DriverError(f"the controller has {n} joints {list(joints)}, the stage "
                                  "driver one channel (a driver of several gives 'joints')")
            self.read, self.write = self._read_one, self._write_one
            self.write_course = lambda vs, rates: course(vs[0], rates[0])
            self._truth = (lambda: [truth()]) if truth is not None else (lambda: self.nan)
            self.true_position = truth if truth is not None else (lambda: NAN)   # the one
            return
        own = tuple(own)
        if n == 1 and len(own) == 1:
            joints = own                 # one joint: the driver's one channel, by any name
        if sorted(own) != sorted(joints):
            raise DriverError(f"the stage driver's channels {list(own)} are not the "
                              f"controller's joints {list(joints)}")
        self._order = [own.index(j) for j in joints]
        self._back = [joints.index(j) for j in own]
        self._vs = [0.0] * n
        self._rs = [0.0] * n
        if self._order == list(range(n)):
            self.read, self.write = self._read_many, driver.write
            self.write_course = course
            self._truth = truth if truth is not None else (lambda: self.nan)
        else:
            self.read, self.write = self._read_mapped, self._write_mapped
            self.write_course = lambda vs, rates: course(self._back_of(vs, self._vs),
                                                         self._back_of(rates, self._rs))
            self._truth = ((lambda: self._mapped(truth())) if truth is not None
                           else (lambda: self.nan))

    def true_positions(self) -> list:
        """The driver's true positions in the joints' order (NaN where it does not know)."""
        return self._truth()

    def _read_one(self):
        t_ns, x = self.driver.read()
        xs = self._xs
        xs[0] = x
        return t_ns, xs

    def _write_one(self, vs) -> None:
        self.driver.write(vs[0])

    def _read_many(self):
        t_ns, xs = self.driver.read()
        return t_ns, xs

    def _mapped(self, values, out=None) -> list:
        xs = self._xt if out is None else out
        for i, k in enumerate(self._order):
            xs[i] = values[k]
        return xs

    def _read_mapped(self):
        t_ns, values = self.driver.read()
        return t_ns, self._mapped(values, self._xs)

    def _back_of(self, values, out) -> list:
        for k, i in enumerate(self._back):
            out[k] = values[i]
        return out

    def _write_mapped(self, vs) -> None:
        self.driver.write(self._back_of(vs, self._vs))


__all__ = ["GROUP", "Channels", "DriverError", "available", "check_joint_limits", "check_limits",
           "load"]
