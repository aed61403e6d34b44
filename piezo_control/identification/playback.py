"""Open loop in the real-time loop: a command sequence played one command per position sample.

:class:`Playback` is what :class:`~piezo_control.realtime.loop.RealtimeLoop` calls in place of
the controller's :class:`~piezo_control.core.cycle.ControlCycle` (the same methods and
attributes, so the loop is unchanged): the loop reads the stage driver, and for each new sample
:meth:`Playback.compute` gives the next command of the excitation, which the loop writes from
its own thread at once (after the last command, the last one holds, as the topic node answers).
For every command it notes, in arrays allocated once (no allocation per sample), the sample's
instant (ROS time, as the loop gives it) and the instant the stage took it (the loop's clock:
what the driver says, or the middle of its write, when the loop writes through
:class:`WriteInstants`; else just before the loop writes): a late tick's command takes effect
inside its sample's interval, and the record says where
(:func:`piezo_control.identification.data.on_grid` gives every command with the interval it
took effect in and the instant inside it, which the fit models).

The rules are the identification's, not the law's: open loop needs no sensor to be safe (the
excitation was checked against the safe range before it started), so a tick without a new
sample writes nothing new and the stage holds its command; no new sample for
``sample_timeout`` (before the first: ``start_timeout``) or a stage driver's error ends the
excitation for good (:attr:`failed` says why) and ramps to ``safe_voltage`` at
``safe_ramp_rate``, as the loop's own stop does (:meth:`begin_stop`). There is no law and no
reference: ``ctrl`` is the playback itself (the loop reads ``ctrl.enabled``, False: no law
runs; ``ctrl.last_output``; ``ctrl.terms()``, none) and :meth:`accept` refuses setpoints.

:class:`JointPlaybacks` is the excitation of several joints through one multi-channel driver,
one joint after another, as the loop's cycles (one :class:`Playback` per joint, as
:class:`~piezo_control.core.joints.JointCycles` holds one ``ControlCycle`` per joint): joint
``i`` plays the excitation over the samples ``[i n, (i + 1) n)`` of the run and holds
``safe_voltage`` (the rest) over every other joint's, so each joint's record is its own
excitation with every other axis at rest (its cross-talk a constant offset). The loop's rules
for several joints apply unchanged: one joint's early end (its channel's gap, a driver error)
ends every joint's. No rclpy.
"""

from __future__ import annotations

from array import array

from piezo_control.core.cycle import slew

NAN = float("nan")


def _no_log(level: str, text: str) -> None:
    return None


class Playback:
    """The excitation ``commands`` (volts, one per sample) as the loop's cycle (see the module
    docstring). ``clock``: the loop's (``now_ns``); timeouts and the ramp rate in s and V/s."""

    def __init__(self, commands, clock, *, safe_voltage: float, safe_ramp_rate: float,
                 sample_timeout: float, start_timeout: float, log=_no_log):
        self.commands = [float(v) for v in commands]
        if not self.commands:
            raise ValueError("the excitation is empty")
        self.n = len(self.commands)
        self.clock = clock
        self.log = log
        self.safe_voltage = float(safe_voltage)
        self.safe_ramp_rate = float(safe_ramp_rate)
        self.sample_timeout_ns = int(sample_timeout * 1e9)
        self.start_timeout_ns = int(start_timeout * 1e9)
        self.ctrl = self               # no controller: the loop's questions are answered here
        self.enabled = False
        self.hold = False
        self.safe_state = False        # ended early: ramping to the safe voltage
        self.origin_ns = None          # the first sample's stamp (the rows' t counts from it)
        self.x_d = self.x_d_dot = self.x_d_ddot = NAN    # no reference
        self.count = 0                 # commands given (samples taken)
        self.stamp_ns = array("q", bytes(8 * self.n))    # each command's sample instant
        self.write_ns = array("q", bytes(8 * self.n))    # ... and when it was written
        self.last_output = self.safe_voltage
        self.failed = None             # why the excitation ended early
        self._first_ns = None          # loop clock: the first watch (the start timeout's origin)
        self._last_good_ns = None
        self._now = 0
        self._ramp_v, self._ramp_t = self.safe_voltage, 0
        self._unwritten = False        # a command given, its write not yet timed

    @property
    def done(self) -> bool:
        """Every command given."""
        return self.count >= self.n

    @property
    def ramp_voltage(self) -> float:
        """The voltage the ramp is at (what the stage holds after a write that failed)."""
        return self._ramp_v

    def terms(self) -> dict:
        return {}

    def accept(self, traj) -> None:
        raise ValueError("identification plays its excitation open loop: no setpoints")

    # -- one sample ---------------------------------------------------------------------------
    def compute(self, t_ns: int, x: float) -> float:
        """The command for the new sample at ``t_ns`` (ROS time)."""
        if self.failed is not None:
            return self.ramp(self._now)
        i = self.count
        if i >= self.n:
            return self.last_output     # the excitation is over: its last command holds
        if self.origin_ns is None:
            self.origin_ns = t_ns
        v = self.commands[i]
        self.stamp_ns[i] = t_ns
        self.write_ns[i] = self.clock.now_ns()    # the loop writes it next (WriteInstants: when)
        self.count = i + 1
        self._unwritten = True
        self.last_output = v
        return v

    def wrote(self, t_ns: int) -> None:
        """The stage took the command of the last new sample at ``t_ns`` (loop clock; from
        :class:`WriteInstants`); later writes of a tick without one change nothing."""
        if self._unwritten:
            self._unwritten = False
            self.write_ns[self.count - 1] = t_ns

    # -- gaps and faults ----------------------------------------------------------------------
    def arrived(self, now_ns: int, x: float | None = None):
        self._now = now_ns
        last, self._last_good_ns = self._last_good_ns, now_ns
        return None if last is None else now_ns - last

    def watch(self, now_ns: int) -> float | None:
        """No new sample at loop-clock ``now_ns``: ends the excitation after the timeout; the
        voltage to write while ramping (None: the stage holds its command)."""
        self._now = now_ns
        if self.failed is not None:
            return self.ramp(now_ns)
        if self._first_ns is None:
            self._first_ns = now_ns
        last = self._last_good_ns
        if last is None:
            if now_ns - self._first_ns > self.start_timeout_ns:
                self._end(now_ns, f"no position sample within {self.start_timeout_ns * 1e-9:g} "
                                  "s of the start: is the stage running?")
                return self.ramp(now_ns)
        elif now_ns - last > self.sample_timeout_ns and not self.done:
            self._end(now_ns, f"the stage stopped giving samples for "
                              f"{(now_ns - last) * 1e-9:.3f} s after {self.count} of "
                              f"{self.n} samples")
            return self.ramp(now_ns)
        return None

    def fault(self, now_ns: int, reason: str) -> float:
        """A stage driver's error: the excitation ends, the output ramps to safe."""
        self._now = now_ns
        self._unwritten = False        # (that write failed: the ramp's are not the command's)
        if self.failed is None:
            self._end(now_ns, f"{reason} after {self.count} of {self.n} samples")
        return self.ramp(now_ns)

    def begin_stop(self, now_ns: int) -> None:
        """The loop is ending: ramp to the safe voltage from here (or on, if ramping)."""
        if not self.safe_state:
            self._ramp_v, self._ramp_t = self.last_output, now_ns

    def _end(self, now_ns: int, reason: str) -> None:
        self.failed = reason
        self.safe_state = True
        self._ramp_v, self._ramp_t = self.last_output, now_ns
        self.log("error", f"{reason}: excitation ended, ramping from {self._ramp_v:g} V to "
                          f"{self.safe_voltage:g} V at {self.safe_ramp_rate:g} V/s")

    def ramp(self, now_ns: int) -> float:
        """The output moved towards safe_voltage at safe_ramp_rate."""
        v = slew(self._ramp_v, self.safe_voltage, self.safe_ramp_rate, now_ns - self._ramp_t)
        self._ramp_v, self._ramp_t = v, now_ns
        self.last_output = v
        return v


class JointPlaybacks:
    """The excitation ``commands`` of each of ``joints`` in turn (see the module docstring):
    ``cycles``, one :class:`Playback` per joint, and what the loop and the node ask of them
    together; the keywords are :class:`Playback`'s, ``safe_voltage`` the rest the joints not
    excited hold. ``segments[i]``: ``(first, stop)``, the samples of joint ``i``'s
    excitation."""

    def __init__(self, joints, commands, clock, *, safe_voltage: float, **kw):
        commands = [float(v) for v in commands]
        n, m = len(commands), len(joints)
        if not n:
            raise ValueError("the excitation is empty")
        self.joints = tuple(joints)
        rest = [float(safe_voltage)] * n
        self.cycles = [Playback(rest * i + commands + rest * (m - 1 - i), clock,
                                safe_voltage=safe_voltage, log=self._relay(i), **kw)
                       for i in range(m)]
        self.segments = tuple((i * n, (i + 1) * n) for i in range(m))
        self.n = n * m
        self._log = _no_log
        self._ended = []               # the joints' indices, in the order they ended

    def _relay(self, i: int):
        def log(level: str, text: str) -> None:
            self._ended.append(i)
            if len(self._ended) == 1:   # one line: every other joint ends with the first
                self._log(level, text)
        return log

    @property
    def log(self):
        return self._log

    @log.setter
    def log(self, fn) -> None:
        self._log = fn

    @property
    def count(self) -> int:
        return self.cycles[0].count

    @property
    def done(self) -> bool:
        return all(c.done for c in self.cycles)

    @property
    def failed(self) -> str | None:
        """Why the excitation ended early (the first joint's reason; named when the joints'
        reasons differ), or None."""
        if not self._ended:
            return None
        first = self.cycles[self._ended[0]].failed
        if all(c.failed == first for c in self.cycles):
            return first
        return f"joint {self.joints[self._ended[0]]!r}: {first}"

    def wrote(self, t_ns: int) -> None:
        for c in self.cycles:
            c.wrote(t_ns)

    def begin_stop(self, now_ns: int) -> None:
        for c in self.cycles:
            c.begin_stop(now_ns)

    def accept(self, goal) -> None:
        raise ValueError("identification plays its excitation open loop: no setpoints")


class WriteInstants:
    """The stage driver the loop writes through, which tells the playback when each command
    took effect: the driver's own ``last_write_ns`` after the write when it has one (the sim
    driver: the instant it applied it), else the middle of the ``write`` call on the loop's
    clock (a DAQ takes the value during the call). The instant noted in
    :meth:`Playback.compute` comes before the loop's own steps to the write, and a microsecond
    of error in the instants puts about 3 % on the fitted mass of the paper stage
    (``bench.identify_realtime``). ``read``, ``start``, ``stop`` and the rest are the
    driver's own."""

    def __init__(self, driver, playback: Playback, clock):
        self._driver, self._playback, self._now = driver, playback, clock.now_ns
        self._write = driver.write
        self._own = hasattr(driver, "last_write_ns")
        self.read, self.start, self.stop = driver.read, driver.start, driver.stop

    def __getattr__(self, name):
        if name == "write_course":     # the excitation is held commands, each at its instant
            raise AttributeError(name)
        return getattr(self._driver, name)

    def write(self, v: float) -> None:
        if self._own:
            self._write(v)
            self._playback.wrote(self._driver.last_write_ns)
            return
        now = self._now
        t0 = now()
        self._write(v)
        self._playback.wrote((t0 + now()) // 2)


__all__ = ["JointPlaybacks", "Playback", "WriteInstants"]
