"""The real-time loop in process, under an injected ideal clock (every tick on its deadline, no
time spent computing), so that every assertion is exact: it reproduces the in-process loop bit
for bit, a stall holds the stage's voltage and the law's gap rules apply with hand-checked
numbers, driver faults lead to the safe voltage, and what the ROS side posts reaches the next
tick. No ROS, no timing."""

import math

import numpy as np
import pytest

from piezo_control.core.cycle import ControlCycle
from piezo_control.core.joint_trajectory import JointTrajectory, Point
from piezo_control.core.timebase import seconds
from piezo_control.realtime import driver as drivers
from piezo_control.realtime.clock import IdealClock
from piezo_control.realtime.handover import (DRIVER_ERROR, ENABLED, HOLD, NO_SAMPLE, SAFE_STATE,
                                             SAMPLE_FIELDS, Mailbox, SampleRing, stamps_ns)
from piezo_control.realtime.loop import RealtimeLoop, Request
from piezo_sim.core.loop import Config, run
from piezo_sim.drivers.sim import PacedSimDriver, SimDriver

T_NS = 400_000            # 2.5 kHz
COL = {n: i for i, n in enumerate(SAMPLE_FIELDS)}


class Rig:
    """A loop with the sim driver under an ideal clock, fed the per-sample stream of the
    trajectory (one point per tick, as the lockstep trajectory node sends it); ``before(k)``
    runs between ticks, as the ROS side would."""

    def __init__(self, cfg=None, ticks=200, stream=True, before=None, driver=None,
                 sim=SimDriver, **ctrl):
        self.cfg = cfg or Config.from_values(controller=ctrl)
        self.cycle = ControlCycle(self.cfg.controller_values, origin_ns=None)
        self.before = before
        self.stream = stream
        self.clock = IdealClock(0, on_sleep=self._between)
        self.sim = sim(self.cfg.plant_values, self.clock)
        self.driver = driver(self.sim) if driver else self.sim
        self.loop = RealtimeLoop(self.driver, self.cycle, T_NS, self.clock,
                                 ring=SampleRing((ticks or 1000) + 16), max_ticks=ticks)

    def _between(self, t_ns):
        k = t_ns // T_NS
        if self.stream:
            x, v, a = self.cfg.trajectory.sample(seconds(t_ns))
            self.loop.inbox.post(("setpoint", JointTrajectory(t_ns, [Point(0, x, v, a)])))
        if self.before is not None:
            self.before(k, self)

    def run(self):
        self.loop.run()
        rows, n, lost = self.loop.ring.read(0)
        assert lost == 0 and n == self.loop.ticks
        return rows


def test_the_loop_under_an_ideal_clock_is_the_in_process_loop_bit_for_bit():
    cfg = Config.from_yaml("config/paper.yaml")
    steps = cfg.default_steps()
    ref = run(cfg, steps)
    rows = Rig(cfg, ticks=steps).run()
    assert np.array_equal(rows[:, COL["v_in"]], ref.v_in)
    assert np.array_equal(rows[:, COL["x"]], ref.x_measured)
    assert np.array_equal(rows[:, COL["x_true"]], ref.x_true)
    assert np.array_equal(rows[:, COL["x_d"]], ref.x_d)
    assert np.array_equal(stamps_ns(rows), np.arange(steps) * T_NS)
    assert np.array_equal(rows[:, COL["t"]], ref.t)      # what the law was given


def test_a_short_stall_holds_the_voltage_skips_the_deadlines_and_is_a_late_tick():
    held = []

    def before(k, rig):
        if k == 100:
            rig.clock.stall(1_500_000)        # the tick of k = 100 wakes 1.5 ms = 3.75 T late
    rig = Rig(ticks=110, before=before)
    stage = rig.sim.stage
    step = stage.step
    stage.step = lambda v: (held.append((stage.t_ns, stage.quantise_command(v))), step(v))[1]
    phi = []
    update = rig.loop.update

    def spy(deadline, now):
        phi.append(rig.cycle.ctrl.phi_hat[3])
        update(deadline, now)
    rig.loop.update = spy
    rows = rig.run()
    stamps = stamps_ns(rows) // T_NS
    # tick 100 took the newest sample by then (103); the grid did not move: the next is 104
    assert list(stamps[98:103]) == [98, 99, 103, 104, 105]
    assert rig.loop.skipped == 3 and rig.loop.late_ticks == 1
    assert rows[100, COL["late_us"]] == 1500.0 and rows[101, COL["late_us"]] == 0.0
    # the stage held the voltage written at tick 99 over the whole stall (samples 99..102)
    v99 = stage.quantise_command(rows[99, COL["v_in"]])
    assert [v for t, v in held if 99 * T_NS <= t < 103 * T_NS] == [v99] * 4
    # no hold (1.6 ms < sensor_timeout 4 ms): a late tick (dt = 4 T > 1.5 T). At rest at
    # x_d = 5 um the course is 0, and (13) integrates over eps k_hat / (alpha (K2 x_d^2 + K3))
    # = 1e-6 * 2e6 / (0.01 * (6.5e5 * 2.5e-11 + 6.5e5)) = 0.307692 ms, not the 1.6 ms since
    # sample 99: dphi_dc = -K3 * 3.07692e-4 * sigma; the error terms are a quarter (T / dt)
    cyc = Rig(ticks=101, before=before)
    cyc.run()
    terms = cyc.cycle.ctrl.terms()
    sigma, e_p = terms["sigma"], terms["e_p"]
    d_dc = cyc.cycle.ctrl.phi_hat[3] - phi[100]
    assert d_dc == pytest.approx(-6.5e5 * 3.0769230769e-4 * sigma, rel=1e-9) and d_dc != 0.0
    assert terms["v_p"] == pytest.approx(-5000.0 * e_p / 4, rel=1e-12)
    assert terms["v_s"] == pytest.approx(-150.0 * sigma / 4, rel=1e-12)
    assert terms["v_d"] == pytest.approx(-31.0 * sigma / 0.16 / 4, rel=1e-12)
    assert rows[100, COL["flags"]] == ENABLED and rig.cycle.hold_episodes == 0


@pytest.mark.parametrize("stall_ns", [0, 1_500_000, 10_000_000], ids=["none", "short", "hold"])
def test_a_driver_whose_clock_paces_the_loop_runs_it_as_the_loops_own_clock_does(stall_ns):
    """``wait_sample`` in place of the loop's sleep: the same ticks, lateness, skipped deadlines
    and voltages, a stall included (the paced sim's clock is the stage's grid)."""
    def before(k, rig):
        if k == 100 and stall_ns:
            rig.clock.stall(stall_ns)
    own, paced = Rig(ticks=140, before=before), Rig(ticks=140, before=before, sim=PacedSimDriver)
    waits = []
    wait = paced.sim.wait_sample
    paced.sim.wait_sample = lambda: (waits.append(1), wait())[1]
    rows_own, rows_paced = own.run(), paced.run()
    assert len(waits) == paced.loop.ticks == 140      # every tick's sleep was the driver's wait
    assert np.array_equal(rows_own, rows_paced, equal_nan=True)
    assert (paced.loop.late_ticks, paced.loop.skipped) == (own.loop.late_ticks, own.loop.skipped)
    assert paced.loop.late_ticks == (1 if stall_ns else 0)
    if stall_ns == 1_500_000:      # as without pacing: tick 100 took sample 103, then 104
        assert list(stamps_ns(rows_paced)[98:103] // T_NS) == [98, 99, 103, 104, 105]
        assert paced.loop.skipped == 3 and rows_paced[100, COL["late_us"]] == 1500.0


def test_a_stall_longer_than_sensor_timeout_is_no_hold_the_fresh_sample_is_a_late_tick():
    # the loop itself was off the CPU for 10 ms (> sensor_timeout, 4 ms): the sample it then
    # reads is fresh (sample 125), so no hold; a late tick of dt = 26 T (99 -> 125)
    def before(k, rig):
        if k == 100:
            rig.clock.stall(10_000_000)
    rig = Rig(ticks=104, before=before)
    phis = {}
    update = rig.loop.update

    def spy(deadline, now):
        update(deadline, now)
        phis[rig.loop.ticks - 1] = (rig.cycle.ctrl.phi_hat, rig.cycle.ctrl.terms())
    rig.loop.update = spy
    rows = rig.run()
    assert rig.cycle.hold_episodes == 0 and rig.cycle.safe_entries == 0
    assert stamps_ns(rows[100:101])[0] // T_NS == 125      # 10 ms = 25 samples later
    phi, terms = phis[100]
    assert terms["v_p"] == pytest.approx(-5000.0 * terms["e_p"] / 26, rel=1e-12)
    assert phi[3] - phis[99][0][3] == pytest.approx(-6.5e5 * 3.0769230769e-4 * terms["sigma"],
                                                    rel=1e-9)
    assert all(int(f) == ENABLED for f in rows[99:104, COL["flags"]])


class Faulty:
    """The sim driver, failing as asked on the ticks ``ks`` (``kind``: raise, nan, stale)."""

    def __init__(self, sim, kind, ks):
        self.sim, self.kind, self.ks = sim, kind, ks
        self.n = 0
        self.last = None
        self.limits = sim.limits
        self.writes = []

    def start(self, now):
        self.sim.start(now)

    def stop(self):
        self.sim.stop()

    def read(self):
        k, self.n = self.n, self.n + 1
        got = self.sim.read()
        if k in self.ks:
            if self.kind == "raise":
                raise OSError(5, "Input/output error")
            if self.kind == "nan":
                return got[0], math.nan
            return self.last
        self.last = got
        return got

    def write(self, v):
        self.writes.append(v)
        self.sim.write(v)


@pytest.mark.parametrize("kind", ["raise", "nan", "stale"])
def test_a_driver_that_fails_leads_to_the_safe_voltage_at_the_slew_limit(kind):
    bad = set(range(100, 400))
    rig = Rig(ticks=420, driver=lambda sim: Faulty(sim, kind, bad),
              safe_timeout=0.02, safe_ramp_rate=1000.0)
    rows = rig.run()
    v = rows[:, COL["v_in"]]
    flags = rows[:, COL["flags"]].astype(int)
    v99 = v[99]
    assert v99 > 5.0                              # moving: far from the 0 V safe voltage
    if kind == "raise":       # an error: the safe state at once, 1000 V/s * 0.4 ms per tick
        first = 100
        assert all(f & DRIVER_ERROR for f in flags[100:400])
        assert "stage driver read failed: OSError" in " ".join(t for _, t in rig.loop.logs._q)
    else:                     # no new sample: hold for sensor_timeout, then the safe state
        assert all(f & NO_SAMPLE for f in flags[100:400])
        assert list(v[100:110]) == [v99] * 10 and all(f & HOLD for f in flags[111:400])
        first = 100 + 50      # safe_timeout = 20 ms = 50 ticks after the last good sample
        while not flags[first] & SAFE_STATE:
            first += 1
        assert first in (149, 150, 151)
    ramp = v[first:400]
    steps = np.diff(np.concatenate(([v[first - 1]], ramp)))
    reached = int(np.argmax(ramp == 0.0))
    assert reached > 0 and np.all(ramp[reached:] == 0.0)
    assert np.allclose(steps[1:reached], -0.4, atol=1e-9)         # the slew limit, exactly
    assert rig.cycle.safe_entries == 1
    # back: the first good sample is computed frozen at the safe voltage, then the law
    assert v[400] == 0.0 and not flags[401] & SAFE_STATE and flags[401] & ENABLED
    assert np.all(np.isfinite(v))


def test_a_write_that_fails_is_the_safe_state_and_the_loop_goes_on():
    class FailingWrite(Faulty):
        def write(self, v):
            if 100 <= self.n <= 110:
                raise OSError(28, "No space left on device")
            self.sim.write(v)
    rig = Rig(ticks=200, driver=lambda sim: FailingWrite(sim, None, set()))
    rows = rig.run()
    flags = rows[:, COL["flags"]].astype(int)
    assert flags[99] & DRIVER_ERROR and rig.cycle.safe_entries == 1
    assert rig.loop.ticks == 200 and rig.loop.driver_errors == 11


def test_what_the_ros_side_posts_reaches_the_next_tick():
    cfg = Config.from_values()
    new = dict(cfg.controller_values, k_p=7000.0)
    posted = {}

    def before(k, rig):
        if k == 50:
            posted["gains"] = Request("call", ("set_gains", (new,)))
            rig.loop.inbox.post(posted["gains"])
        if k == 60:
            posted["off"] = Request("call", ("set_enabled", (False,)))
            rig.loop.inbox.post(posted["off"])
        if k == 70:
            rig.loop.inbox.post(Request("call", ("set_enabled", (True,))))
    rig = Rig(cfg, ticks=80, before=before)
    gains_at = {}
    update = rig.loop.update

    def spy(deadline, now):
        update(deadline, now)
        gains_at[rig.loop.ticks - 1] = rig.cycle.ctrl.gains.k_p
    rig.loop.update = spy
    rows = rig.run()
    assert gains_at[49] == 5000.0 and gains_at[50] == 7000.0 and posted["gains"].done.is_set()
    assert posted["off"].result == "disabled: publishing 0 V"
    flags = rows[:, COL["flags"]].astype(int)
    assert all(rows[60:70, COL["v_in"]] == 0.0) and not any(flags[60:70] & ENABLED)
    assert flags[70] & ENABLED
    # the setpoint stream itself: each tick's point is the reference of that tick
    assert np.array_equal(rows[:, COL["x_d"]],
                          [cfg.trajectory.sample(seconds(k * T_NS))[0] for k in range(80)])


def test_a_setpoint_the_reference_refuses_is_handed_back_with_its_reason():
    def before(k, rig):
        if k == 10:   # all its points in the past: JTC refuses it whole
            rig.loop.inbox.post(("setpoint", JointTrajectory(1, [Point(0, 1e-6)])))
    rig = Rig(ticks=20, before=before)
    rig.run()
    assert rig.loop.refused.take()[0] == "trajectory ends in the past"
    assert rig.loop.refused.take() is None


def test_stop_ramps_to_the_safe_voltage_and_leaves_it_written():
    def before(k, rig):
        if k == 100:
            rig.loop._stop.set()
    rig = Rig(ticks=None, before=before, safe_ramp_rate=2000.0)
    rig.loop.max_ticks = None
    rows = rig.run()
    v = rows[:, COL["v_in"]]
    assert v[99] > 5.0 and v[-1] == 0.0 and v[100] == v[99]      # from where it was
    assert np.allclose(np.diff(v[100:])[:-1], -0.8, atol=1e-9)    # 2000 V/s * 0.4 ms
    assert rig.sim.clocked._writes[-1][1] == 0.0 and rig.cycle.safe_entries == 0


def test_a_driver_is_found_by_its_entry_point_name_and_an_unknown_one_is_named():
    assert drivers.load("sim") is SimDriver and "sim" in drivers.available()
    with pytest.raises(drivers.DriverError, match="no stage driver named 'nope'.*installed: "):
        drivers.load("nope")


def test_the_controllers_range_must_lie_within_the_drivers_limits():
    sim = SimDriver({}, IdealClock())
    drivers.check_limits(sim, -20.0, 120.0)
    with pytest.raises(drivers.DriverError, match=r"\[-20, 150\] V is not within"):
        drivers.check_limits(sim, -20.0, 150.0)


def test_the_mailbox_keeps_order_and_the_ring_never_returns_a_torn_row():
    box = Mailbox()
    for i in range(5):
        box.post(i)
    assert [box.take() for _ in range(6)] == [0, 1, 2, 3, 4, None]
    ring = SampleRing(8)
    for k in range(20):
        ring.put(k * T_NS, float(k), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0)
    rows, n, lost = ring.read(0)
    assert n == 20 and lost == 13 and list(rows[:, COL["t"]]) == [13.0 + i for i in range(7)]
    rows, n2, lost = ring.read(n)
    assert len(rows) == 0 and n2 == 20 and lost == 0
