"""Late ticks: the law's rules for a sample that comes more than 1.5 periods after the last, with
hand-checked numbers, and every timing threshold of the loop and the gap rules at its edge (a
nanosecond, or a tick, either side): the deadline skip and the late-tick count at one and two
periods, the law's 1.5 periods, a watched gap at one and two ``sensor_timeout``s, a stall of the
loop itself at one and two ``sensor_timeout``s and at ``safe_timeout``. No ROS, no timing."""

import math

import numpy as np
import pytest

from piezo_control.core.cycle import ControlCycle
from piezo_control.core.law import LATE_TICK_PERIODS, Gains, RobustAdaptiveController
from piezo_control.core.schemas import CONTROLLER, gains_from
from piezo_control.realtime.clock import IdealClock
from piezo_control.realtime.handover import HOLD, SAFE_STATE, SAMPLE_FIELDS, SampleRing, stamps_ns
from piezo_control.realtime.loop import RealtimeLoop
from piezo_sim.core.loop import Config
from piezo_sim.drivers.sim import SimDriver
from piezo_control.core.joint_trajectory import JointTrajectory, Point

T = 4e-4
T_NS = 400_000
COL = {n: i for i, n in enumerate(SAMPLE_FIELDS)}


def law(**g):
    return RobustAdaptiveController(Gains(sample_period=T, **g))


def test_a_late_tick_scales_the_error_terms_bounds_the_step_and_takes_the_course():
    # two samples on time at rest (x = x_d = 5 um: nothing adapts), then one 4 T later, 1 um
    # below a reference that has moved to 6 um, 1 mm/s, 0.05 m/s^2
    c = law()
    c.update(0.0, 5e-6, 5e-6, 0.0, 0.0)
    c.update(T, 5e-6, 5e-6, 0.0, 0.0)
    assert c.phi_hat == (0.0,) * 4
    v = c.update(T + 4 * T, 4e-6, 6e-6, 1e-3, 0.05)
    t = c.terms()
    # e_p = -2 um; x_dot_hat = -1 um / 1.6 ms = -6.25e-4, e_p_dot = -1.625e-3 m/s;
    # s = -2/sqrt(5) = -0.894427; s_dot = eps^2/h^3 e_p_dot = -145.3444;
    # sigma = -1.625e-3 + 0.01 s = -1.0569272e-2; x_eq_ddot = 0.05 + 1.453444 = 1.503444
    assert t["sigma"] == pytest.approx(-0.01056927190999916, rel=1e-12)
    assert t["x_eq_ddot"] == pytest.approx(1.503444185374863, rel=1e-12)
    # the error terms at T / dt = 1/4: v_p = 5000 * 2e-6 / 4, v_v = 200 * 1.625e-3 / 4,
    # v_s = 150 * 1.0569272e-2 / 4, v_d = 31 * (1.0569272e-2 / 0.16) / 4, and v_eq =
    # 0.1 (0.05 + (1.503444 - 0.05) / 4): the feed-forward 0.1 * 0.05 stays whole
    assert t["v_p"] == pytest.approx(0.0025, rel=1e-12)
    assert t["v_v"] == pytest.approx(0.08125, rel=1e-12)
    assert t["v_s"] == pytest.approx(0.3963476966249685, rel=1e-12)
    assert t["v_d"] == pytest.approx(0.5119491081405843, rel=1e-12)
    assert t["v_eq"] == pytest.approx(0.041336104634371575, rel=1e-12)
    # (13) over min(T, 0.8 ms, eps k_hat / (alpha sum K_i w_i^2)), w = (0.05, 1e-3, 6e-6, 1):
    # 1e-6 * 2e6 / (0.01 * 6.5e5 * 1.002501) = 0.306925 ms, so dphi = -K w step sigma:
    # (0.105429, 2.10858e-3, 1.26515e-5, 2.10858)
    p0, p1, p2, p3 = c.phi_hat
    assert p0 == pytest.approx(0.10542904106449386, rel=1e-10)
    assert p1 == pytest.approx(0.002108580821289877, rel=1e-10)
    assert p2 == pytest.approx(1.2651484927739262e-05, rel=1e-10)
    # the course, into phi_hat_dc: (m_hat - m_eq - p0) 0.05 + (b_hat - p1) 1e-3
    # + (k_hat - p2) 1e-6 = -0.00502145 + 2.9999979 + 2.0 = 4.9949764 V
    assert p3 == pytest.approx(2.10858 + 4.994976439353302, rel=1e-5)
    assert p3 == pytest.approx(7.1035572606431785, rel=1e-10)
    assert v == pytest.approx(8.142213730753058, rel=1e-10)


@pytest.mark.parametrize("K, max_step, step", [
    (6.5e5, 8e-4, 1e-6 * 2e6 / (0.01 * 6.5e5)),    # the paper's: the bound, 0.3077 ms < T
    (1e5, 8e-4, T),                               # bound 2 ms: at most one period
    (1e5, 0.0, T),                                # no max_adaptation_step: still one period
])
def test_a_late_tick_integrates_13_over_at_most_one_period(K, max_step, step):
    # at rest at x_d = 0 (w = (0, 0, 0, 1)), 3 um below: sigma = alpha s, e_p_dot = 0
    c = law(K_inv=(K,) * 4, max_adaptation_step=max_step)
    for t in (0.0, T):
        c.update(t, -3e-6, 0.0, 0.0, 0.0)
    dc = c.phi_hat[3]
    c.update(T + 10 * T, -3e-6, 0.0, 0.0, 0.0)
    sigma = 0.01 * (-3e-6 / math.hypot(1e-6, 3e-6))
    assert c.terms()["sigma"] == pytest.approx(sigma, rel=1e-12)
    assert c.phi_hat[3] - dc == pytest.approx(-K * step * sigma, rel=1e-12)


@pytest.mark.parametrize("dt_ns, late", [(600_000 - 1, False), (600_000 + 1, True)])
def test_a_tick_is_late_beyond_one_and_a_half_periods_exactly(dt_ns, late):
    assert LATE_TICK_PERIODS == 1.5
    dt = dt_ns * 1e-9
    args = [(0.0, 5e-6, 5e-6, 0.0, 0.0), (T, 4.9e-6, 5e-6, 0.0, 0.0),
            (T + dt, 4.5e-6, 5.5e-6, 1e-3, 0.0)]
    ruled, printed = law(), law(late_tick_rules=False)
    for a in args:
        v_r, v_p = ruled.update(*a), printed.update(*a)
    tr, tp = ruled.terms(), printed.terms()
    if late:      # the error terms at T / dt
        assert tr["v_p"] == pytest.approx(tp["v_p"] * T / dt, rel=1e-12) and v_r != v_p
    else:         # within 1.5 periods: the law as printed, bit for bit
        assert v_r == v_p and tr == tp and ruled.phi_hat == printed.phi_hat


def test_no_late_tick_rules_without_a_sample_period_or_on_time():
    # Gains() alone (no loop rate) never has late ticks; a loop on time never sees them
    a, b = RobustAdaptiveController(Gains()), law()
    for k in range(50):
        x = 5e-6 + 1e-7 * math.sin(k)
        assert a.update(k * T, x, 5e-6, 0.0, 0.0) == b.update(k * T, x, 5e-6, 0.0, 0.0)
    assert gains_from(CONTROLLER.validate({})).sample_period == 1 / 2500.0


def test_the_course_is_not_taken_while_disabled_nor_into_a_saturation_it_deepens():
    c = law()
    c.update(0.0, 5e-6, 5e-6, 0.0, 0.0)
    c.set_enabled(False, 0.0)
    c.update(5 * T, 5e-6, 30e-6, 0.0, 0.0)          # late, the reference 25 um on: disabled
    assert c.phi_hat == (0.0,) * 4 and c.last_output == 0.0
    # at v_max, a course upwards would deepen the saturation: only (13) moves phi_hat_dc
    s = law(phi_hat_0=(0.0, 0.0, 0.0, 200.0), phi_hat_max=(1e3, 1e6, 1e9, 1e3))
    s.update(0.0, 5e-6, 5e-6, 0.0, 0.0)
    s.update(T, 5e-6, 5e-6, 0.0, 0.0)
    before = s.phi_hat[3]
    v = s.update(5 * T, 5e-6, 30e-6, 0.0, 0.0)
    assert v == 120.0 and s.phi_hat[3] - before < 1.0     # not the 50 V of the course


# -- the loop's thresholds, under the ideal clock ---------------------------------------------

class Rig:
    """The loop with the sim driver at rest at 5 um (a held point), ``before(k, rig)`` between
    ticks; ``values``: controller parameters over the defaults."""

    def __init__(self, ticks, before=None, driver=None, **values):
        cfg = Config.from_values(controller=values)
        self.cycle = ControlCycle(cfg.controller_values, origin_ns=None)
        self.clock = IdealClock(0, on_sleep=self._between)
        self.before = before
        self.sim = SimDriver(cfg.plant_values, self.clock)
        self.loop = RealtimeLoop(driver(self.sim) if driver else self.sim, self.cycle, T_NS,
                                 self.clock, ring=SampleRing(ticks + 64), max_ticks=ticks)
        self.loop.post(("setpoint", JointTrajectory(0, [Point(0, 5e-6)])))

    def _between(self, t_ns):
        if self.before is not None:
            self.before(t_ns // T_NS, self)

    def run(self):
        self.loop.run()
        return self.loop.ring.read(0)[0]


def stalled(stall_ns, ticks=30, at=20, **values):
    def before(k, rig):
        if k == at:
            rig.clock.stall(stall_ns)
    rig = Rig(ticks, before, **values)
    return rig, rig.run()


@pytest.mark.parametrize("stall_ns, skipped, late, next_stamp", [
    (T_NS - 1, 0, 0, 20),          # late by less than a period: its own sample, no skip
    (T_NS + 1, 1, 1, 21),          # just past one period: one deadline skipped, counted late
    (2 * T_NS - 1, 1, 1, 21),
    (2 * T_NS + 1, 2, 1, 22),      # just past two: two skipped, still one late tick
])
def test_the_deadline_skip_and_the_late_tick_count_at_one_and_two_periods(stall_ns, skipped,
                                                                         late, next_stamp):
    rig, rows = stalled(stall_ns)
    loop = rig.loop
    assert loop.skipped == skipped and loop.late_ticks == late
    assert loop.max_late_ns == stall_ns
    stamps = stamps_ns(rows) // T_NS
    assert stamps[20] == next_stamp and stamps[21] == next_stamp + 1     # the grid kept
    assert rows[20, COL["late_us"]] == stall_ns * 1e-3


@pytest.mark.parametrize("stall_ns, late_tick", [(T_NS - 1, False), (T_NS + 1, True)])
def test_the_law_sees_a_late_tick_once_a_sample_is_missed(stall_ns, late_tick):
    # the sim samples on the grid: woken late by less than a period, the tick reads its own
    # sample (dt = T); past a period, the next one (dt = 2 T > 1.5 T): the error terms halve
    rig, _ = stalled(stall_ns, ticks=21)
    t = rig.cycle.ctrl.terms()
    kp = 5000.0 * (0.5 if late_tick else 1.0)
    assert t["v_p"] == pytest.approx(-kp * t["e_p"], rel=1e-12)


class Stale:
    """The sim driver whose sample stops advancing on ticks ``first <= n < first + count``."""

    def __init__(self, sim, first, count):
        self.sim, self.first, self.count = sim, first, count
        self.limits = sim.limits
        self.n, self.last = 0, None

    def start(self, now):
        self.sim.start(now)

    def stop(self):
        self.sim.stop()

    def read(self):
        n, self.n = self.n, self.n + 1
        got = self.sim.read()
        if self.first <= n < self.first + self.count:
            return self.last
        self.last = got
        return got

    def write(self, v):
        self.sim.write(v)


@pytest.mark.parametrize("timeouts, ticks_stale, holds", [
    # sensor_timeout = 4 ms = 10 T; the gap at the n-th stale tick is n T since the last good
    (1, 10, False),     # 4 ms exactly: not longer than sensor_timeout
    (1, 11, True),      # 4.4 ms: a hold from that tick
    (2, 20, True),      # 8 ms, two timeouts: still a hold, not the safe state
    (2, 21, True),
])
def test_a_watched_gap_holds_past_sensor_timeout_at_one_and_two_timeouts(timeouts, ticks_stale,
                                                                         holds):
    rig = Rig(60, driver=lambda sim: Stale(sim, 20, ticks_stale))
    rows = rig.run()
    flags = rows[:, COL["flags"]].astype(int)
    gap = flags[20:20 + ticks_stale]
    assert bool(any(gap & HOLD)) is holds and not any(flags & SAFE_STATE)
    if holds:      # from the 11th stale tick on (gap 11 T = 4.4 ms > 4 ms)
        assert not any(gap[:10] & HOLD) and all(gap[10:] & HOLD)
        assert rig.cycle.hold_episodes == 1
    assert rig.cycle.safe_entries == 0


@pytest.mark.parametrize("over_ns", [-1, 1])
def test_a_watched_gap_holds_exactly_past_sensor_timeout(over_ns):
    # sensor_timeout one nanosecond either side of 10 T: the 10th stale tick holds, or not
    rig = Rig(40, driver=lambda sim: Stale(sim, 20, 10),
              sensor_timeout=(10 * T_NS + over_ns) * 1e-9)
    flags = rig.run()[:, COL["flags"]].astype(int)
    assert bool(flags[29] & HOLD) is (over_ns < 0) and not any(flags[20:29] & HOLD)


@pytest.mark.parametrize("stall_ns", [4_000_000 + 1, 8_000_000 + 1])
def test_a_stall_of_the_loop_past_one_or_two_sensor_timeouts_is_no_hold(stall_ns):
    # the loop slept through 1 or 2 sensor_timeouts; the sample it reads is fresh: a late tick
    rig, rows = stalled(stall_ns)
    flags = rows[:, COL["flags"]].astype(int)
    assert not any(flags & (HOLD | SAFE_STATE)) and rig.cycle.hold_episodes == 0
    dt = (stamps_ns(rows[20:21])[0] - stamps_ns(rows[19:20])[0]) * 1e-9
    assert dt == pytest.approx(T + (stall_ns // T_NS) * T, rel=1e-12)


@pytest.mark.parametrize("over_ns, safe", [(-1, False), (1, True)])
def test_a_stall_of_the_loop_past_safe_timeout_is_the_safe_state(over_ns, safe):
    # the gap the loop sees at its late tick is T + the stall (the last good sample was the
    # tick before): safe_timeout = 20 ms exactly, a nanosecond either side
    rig, rows = stalled(20_000_000 - T_NS + over_ns, ticks=30, safe_timeout=0.02)
    assert rig.cycle.safe_entries == (1 if safe else 0)
    flags = rows[:, COL["flags"]].astype(int)
    assert not any(flags[21:] & SAFE_STATE)      # left at once: the sample that came is good
    assert np.all(np.isfinite(rows[:, COL["v_in"]]))


# -- a buffered output that follows the law's course ---------------------------------------------

def test_a_stage_given_a_course_follows_it_between_writes_up_to_its_horizon():
    from piezo_sim.core.clocked import ClockedStage
    from piezo_sim.core.plant import Stage, StageParams
    stage = Stage(StageParams())
    applied = []
    step = stage.step
    stage.step = lambda v: (applied.append(v), step(v))[1]
    c = ClockedStage(stage, 0)
    c.write(0, 10.0, 1000.0, 2_000_000)        # 10 V, then 1000 V/s for at most 2 ms
    c.advance_to(10 * T_NS)
    # interval 0 holds the write; interval j starts j * 0.4 ms later: 10 + 0.4 j V, to 12 V
    assert applied == pytest.approx([10.0, 10.4, 10.8, 11.2, 11.6, 12.0, 12.0, 12.0, 12.0,
                                     12.0], abs=1e-12)
    c.write(10 * T_NS, 5.0)                    # a write without a rate: held, the course ends
    c.advance_to(13 * T_NS)
    assert applied[10:] == [5.0, 5.0, 5.0]


def _course_run(horizon, stall_at=None, stall_ns=0, ticks=600):
    from piezo_control.core.joint_trajectory import knots_of
    cfg = Config.from_values(plant={"course_horizon": horizon})
    clock = IdealClock(0)

    def on_sleep(t_ns):
        if stall_at is not None and t_ns == stall_at * T_NS:
            clock.stall(stall_ns)
    clock.on_sleep = on_sleep
    cycle = ControlCycle(cfg.controller_values, origin_ns=None)
    loop = RealtimeLoop(SimDriver(cfg.plant_values, clock), cycle, T_NS, clock,
                        ring=SampleRing(ticks + 16), max_ticks=ticks)
    loop.post(("setpoint", JointTrajectory(0, knots_of(cfg.trajectory))))
    loop.run()
    return loop, loop.ring.read(0)[0]


def test_the_course_is_unused_on_time_and_followed_through_a_stall():
    held, rows_h = _course_run(0.0)
    course, rows_c = _course_run(0.01)
    assert course.io.takes_course and not held.io.takes_course
    for f in ("v_in", "x", "x_true"):                 # on time: never used, bit for bit
        assert np.array_equal(rows_h[:, COL[f]], rows_c[:, COL[f]]), f
    c = course.cycle
    assert c.course_rate() == pytest.approx(2e6 * c.x_d_dot + 3000.0 * c.x_d_ddot, rel=1e-12)
    # a 4 ms stall at 0.125 s, near the first move's peak velocity (1.1 mm/s): held, the stage
    # falls 3.43 um behind; on its course 0.64 um (the nominal stage's k_hat is below the
    # stiffness the hysteresis adds on a stroke)
    errs = {}
    for h in (0.0, 0.01):
        _, rows = _course_run(h, stall_at=312, stall_ns=4_000_000, ticks=340)
        t = stamps_ns(rows) * 1e-9
        x_d = np.array([Config.from_values().trajectory.sample(v)[0] for v in t])
        errs[h] = np.max(np.abs(rows[300:, COL["x_true"]] - x_d[300:]))
    assert errs[0.0] > 3e-6 and errs[0.01] < 0.25 * errs[0.0]
