"""Identification through a stage driver, in process: the excitation played open loop by the
real-time loop (``Playback``), recorded from its ring (``LoopRecord``) into a bag, under an
injected ideal clock so that every assertion is exact. No ROS, no timing."""

import math

import numpy as np
import pytest

from piezo_control.identification.data import load_response, on_grid
from piezo_control.identification.fit import IdentificationError
from piezo_control.identification.playback import Playback
from piezo_control.identification.record import (POSITION_TYPE, VOLTAGE_TYPE, LoopRecord)
from piezo_control.identification.schema import IDENTIFY
from piezo_control.realtime.clock import IdealClock
from piezo_control.realtime.handover import SAMPLE_FIELDS, SampleRing
from piezo_control.realtime.loop import RealtimeLoop
from piezo_control.recording.bag import BagSink
from piezo_sim.core.loop import Config, open_loop
from piezo_sim.drivers.sim import SimDriver

T_NS = 400_000            # 2.5 kHz
SHORT = {"loops": 1, "chirp_s": 0.05, "binary_s": 0.02, "step_hold_s": 0.005}


class Rig:
    """The sim driver, the playback and the record under an ideal clock; ``before(k, rig)``
    runs between ticks (the ROS side: here it also takes the ring into the bag every 64)."""

    def __init__(self, tmp_path, commands, before=None, driver=None, safe=0.0, ring=None,
                 plant=None):
        self.cfg = Config.from_yaml("config/paper.yaml")
        self.clock = IdealClock(0, on_sleep=self._between)
        self.sim = SimDriver({**self.cfg.plant_values, **(plant or {})}, self.clock)
        self.driver = driver(self.sim) if driver else self.sim
        self.playback = Playback(commands, self.clock, safe_voltage=safe, safe_ramp_rate=1000.0,
                                 sample_timeout=0.01, start_timeout=0.01)
        self.ring = ring or SampleRing(len(commands) + 4096)
        self.loop = RealtimeLoop(self.driver, self.playback, T_NS, self.clock, ring=self.ring)
        self.bag = tmp_path / "bag"
        self.sink = BagSink(str(self.bag), recorder="test")
        self.record = LoopRecord(self.sink, self.sink.add_topic("/position", POSITION_TYPE),
                                 self.sink.add_topic("/voltage", VOLTAGE_TYPE), "piezo",
                                 self.playback, self.ring, 0)
        self.before = before
        self.writes = []

    def _between(self, t_ns):
        k = t_ns // T_NS
        if k % 64 == 0:
            self.record.take()
        if self.before is not None:
            self.before(k, self)
        if self.playback.done or self.playback.failed:
            self.loop.stop()          # (no thread: only the flag, taken at the next tick)

    def run(self):
        start = self.sim.start

        def spied_start(now):        # every write the stage gets, with its instant
            start(now)
            cw = self.sim.clocked.write
            self.sim.clocked.write = lambda t, v: (self.writes.append((t, v)), cw(t, v))[1]
        self.sim.start = spied_start
        self.loop.run()
        self.record.finish()
        self.sink.close()
        return self


def excitation(**over):
    return IDENTIFY.build(IDENTIFY.validate({**SHORT, **over})).excitation


def test_the_excitation_played_by_the_loop_is_the_lockstep_run_bit_for_bit(tmp_path):
    v_ref = excitation()
    rig = Rig(tmp_path, v_ref).run()
    _, _, x_ref = open_loop(rig.cfg.stage, v_ref)      # the identify node's lockstep run
    n = len(v_ref)
    assert rig.playback.count == n and rig.playback.failed is None and rig.record.lost == 0
    # what the loop wrote: the excitation, each command at its sample's instant
    assert [v for _, v in rig.writes[:n]] == [float(u) for u in v_ref]
    assert [t for t, _ in rig.writes[:n]] == [k * T_NS for k in range(n)]
    # what was recorded: every sample, the lockstep ones, and the commands they got
    assert rig.record.stamps == [k * T_NS for k in range(n)]
    assert rig.record.x == list(x_ref) and rig.record.v == [float(u) for u in v_ref]
    t, v, x, cmd = rig.record.response(T_NS)
    assert list(x) == list(x_ref) and list(v) == [float(u) for u in v_ref]
    # every command at its sample, the start of its interval
    assert list(cmd.k) == list(range(n)) and not cmd.s.any() and list(cmd.v) == list(v)
    # the bag gives the same response to `identify --bag`
    tb, vb, xb, cb = load_response(str(rig.bag))
    assert list(tb) == list(t) and list(vb) == list(v) and list(xb) == list(x)
    assert all(np.array_equal(a, b) for a, b in zip(cb, cmd))
    # the loop's rows: the state columns of an open loop (no law, no reference)
    rows, _, _ = rig.ring.read(0)
    col = {c: i for i, c in enumerate(SAMPLE_FIELDS)}
    assert np.all(rows[:n, col["flags"]] == 0) and np.all(np.isnan(rows[:n, col["x_d"]]))


def test_a_late_tick_and_a_stall_are_recorded_where_they_took_effect(tmp_path):
    def before(k, rig):
        if k == 40:
            rig.clock.stall(T_NS // 4)        # tick 40 wakes 100 us late: a late write
        if k == 60:
            rig.clock.stall(3 * T_NS // 4)    # tick 60 wakes 300 us late
        if k == 80:
            rig.clock.stall(2 * T_NS + T_NS // 4)   # tick 80 sleeps through 2 deadlines
    v_ref = excitation()
    rig = Rig(tmp_path, v_ref, before=before).run()
    rec = rig.record
    # tick 40: its sample is grid instant 40, its command took effect 100 us into the interval
    assert rec.stamps[40] == 40 * T_NS and rec.effect[40] == 40 * T_NS + T_NS // 4
    assert (40 * T_NS + T_NS // 4, rec.v[40]) in rig.writes       # as the stage got it
    # tick 80 woke at 82.25 T: it read grid instant 82; 80 and 81 were never read
    assert rec.stamps[79:81] == [79 * T_NS, 82 * T_NS] and rec.effect[80] == 82 * T_NS + T_NS // 4
    assert rec.v[80] == float(v_ref[80])       # the excitation goes on where it was: no command
    t, v, x, cmd = rec.response(T_NS)          # is lost, the stage held the previous one longer
    assert np.isnan(x[80]) and np.isnan(x[81]) and np.isfinite(x).sum() == len(v_ref)
    assert len(v) == len(v_ref) + 2
    # each command in the interval it took effect in, at the instant it did (ns into it)
    at = dict(zip(cmd.k.tolist(), np.round(cmd.s * 1e9).astype(int).tolist()))
    assert at[40] == T_NS // 4 and at[39] == 0 and at[60] == 3 * T_NS // 4 and at[61] == 0
    assert 80 not in at and 81 not in at and at[82] == T_NS // 4    # the stall: held
    assert sorted(k for k, s in at.items() if s) == [40, 60, 82]
    # per row: the command in effect at the end of the interval
    assert v[40] == rec.v[40] and v[60] == rec.v[60] and v[80] == v[81] == rec.v[79]
    assert v[82] == rec.v[80] and v[83] == rec.v[81]
    # and the bag says the same
    tb, vb, xb, cb = load_response(str(rig.bag))
    assert np.array_equal(vb, v) and np.array_equal(xb, x, equal_nan=True)
    assert all(np.array_equal(a, b) for a, b in zip(cb, cmd))


def test_on_grid_by_hand():
    T = 1000
    t, v, x, cmd = on_grid([0, T, 2 * T, 5 * T], [1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0],
                           [0, T + 250, 2 * T + 700, 5 * T + 400], T)
    assert list(t) == pytest.approx([0.0, 1e-6, 2e-6, 3e-6, 4e-6, 5e-6], abs=1e-18)
    assert list(v) == [10.0, 20.0, 30.0, 30.0, 30.0, 40.0]
    assert list(cmd.k) == [0, 1, 2, 5] and list(cmd.v) == [10.0, 20.0, 30.0, 40.0]
    assert list(cmd.s) == pytest.approx([0.0, 250e-9, 700e-9, 400e-9], abs=1e-18)
    assert list(x[[0, 1, 2, 5]]) == [1.0, 2.0, 3.0, 4.0] and np.isnan(x[3]) and np.isnan(x[4])
    # two commands taking effect in one interval: both, each at its instant; the row has the
    # last
    _, v, _, cmd = on_grid([0, T, 2 * T], [0.0] * 3, [10.0, 20.0, 30.0], [0, 2 * T + 50,
                                                                          2 * T + 100], T)
    assert list(v) == [10.0, 10.0, 30.0] and list(cmd.k) == [0, 2, 2]
    assert list(cmd.s) == pytest.approx([0.0, 50e-9, 100e-9], abs=1e-18)
    # a command effective before its sample takes effect at the sample
    _, v, _, cmd = on_grid([0, T], [0.0, 1.0], [1.0, 2.0], [0, 0], T)
    assert list(v) == [1.0, 2.0] and not cmd.s.any()
    with pytest.raises(IdentificationError, match="not on a grid"):
        on_grid([0, T, 2 * T + 300], [0.0] * 3, [0.0] * 3, [0] * 3, T)


class Failing:
    """The sim driver whose read raises from the sample ``at`` on."""

    def __init__(self, sim, at):
        self.sim, self.at, self.n = sim, at, 0
        self.limits = sim.limits

    def start(self, now):
        self.sim.start(now)

    def stop(self):
        self.sim.stop()

    def read(self):
        self.n += 1
        if self.n > self.at:
            raise OSError("DAQ gone")
        return self.sim.read()

    def write(self, v):
        self.sim.write(v)


def test_a_driver_that_fails_ends_the_excitation_and_ramps_to_the_safe_voltage(tmp_path):
    v_ref = excitation()
    i0 = int(np.argmax(v_ref >= 20.0)) + 5          # in the middle of the excitation, at 20 V
    rig = Rig(tmp_path, v_ref, driver=lambda sim: Failing(sim, i0)).run()
    pb = rig.playback
    assert pb.count == i0 and pb.failed.startswith("stage driver error after")
    assert f"after {i0} of {len(v_ref)} samples" in pb.failed
    # the ramp: from the last command (at the failed tick) down at 1000 V/s, 0.4 V a tick, to 0 V
    ramp = [v for _, v in rig.writes[i0:]]
    assert ramp[0] == float(v_ref[i0 - 1]) and ramp[1] == pytest.approx(ramp[0] - 0.4)
    assert all(b <= a for a, b in zip(ramp, ramp[1:])) and ramp[-1] == 0.0
    assert rig.loop.v == 0.0 and len(rig.record.stamps) == i0


def test_a_write_that_fails_ends_the_excitation_and_ramps_from_the_command(tmp_path):
    """A driver whose write raises: the excitation ends, the loop takes the playback's ramp
    voltage and ramps from the command it could not write, as the controller's cycle does
    (every command is inside the checked range), down to the safe voltage."""
    class FailingWrite(Failing):
        def read(self):
            return self.sim.read()

        def write(self, v):
            self.n += 1
            if self.n == self.at:
                raise OSError("DAC gone")
            self.sim.write(v)
    v_ref = excitation()
    i0 = int(np.argmax(v_ref >= 20.0)) + 5
    rig = Rig(tmp_path, v_ref, driver=lambda sim: FailingWrite(sim, i0)).run()
    pb = rig.playback
    assert pb.failed == f"stage driver error after {i0} of {len(v_ref)} samples"
    assert [v for _, v in rig.writes[:i0 - 1]] == [float(u) for u in v_ref[:i0 - 1]]
    ramp = [v for _, v in rig.writes[i0 - 1:]]          # (the i0-th write did not happen)
    assert ramp[0] == pytest.approx(float(v_ref[i0 - 1]) - 0.4)   # 1000 V/s: 0.4 V a tick
    assert all(b <= a for a, b in zip(ramp, ramp[1:])) and ramp[-1] == 0.0
    assert rig.loop.v == 0.0


def test_a_stage_that_stops_giving_samples_ends_the_excitation(tmp_path):
    class Stale(Failing):
        def read(self):
            self.n += 1
            out = self.sim.read()
            if self.n > self.at:
                return self.frozen
            self.frozen = out
            return out
    v_ref = excitation()
    rig = Rig(tmp_path, v_ref, driver=lambda sim: Stale(sim, 300)).run()
    assert rig.playback.count == 300
    # sample_timeout 10 ms = 25 ticks without a new sample: then it ends
    assert "stopped giving samples for 0.010" in rig.playback.failed
    assert rig.loop.v == 0.0


def test_each_command_is_timed_at_the_middle_of_the_drivers_write(tmp_path):
    """Through ``WriteInstants`` the record holds when the stage took each command: a driver
    whose write takes 3 us (the ideal clock moved on by it) has each command 1.5 us after its
    sample (the middle of the write), where without it the instant before the write (0 us) is
    noted; a driver with ``last_write_ns`` has its own instant (the sim's, 3 us in)."""
    from piezo_control.identification.playback import WriteInstants

    class Slow(Failing):
        def read(self):
            return self.sim.read()

        def write(self, v):
            self.sim.clock.t_ns += 3_000
            self.sim.write(v)
    v_ref = excitation()
    rig = Rig(tmp_path, v_ref, driver=lambda sim: Slow(sim, 0))
    rig.loop = RealtimeLoop(WriteInstants(rig.driver, rig.playback, rig.clock), rig.playback,
                            T_NS, rig.clock, ring=rig.ring)
    rig.run()
    pb = rig.playback
    assert pb.count == len(v_ref)          # (each tick woke on its deadline, read its sample)
    assert {w - s for w, s in zip(pb.write_ns, pb.stamp_ns)} == {1_500}
    pb = Rig(tmp_path / "plain", v_ref, driver=lambda sim: Slow(sim, 0)).run().playback
    assert {w - s for w, s in zip(pb.write_ns, pb.stamp_ns)} == {0}

    class Own(Slow):          # a driver that says when it took the value: the sim's, 3 us in
        @property
        def last_write_ns(self):
            return self.sim.last_write_ns
    rig = Rig(tmp_path / "own", v_ref, driver=lambda sim: Own(sim, 0))
    rig.loop = RealtimeLoop(WriteInstants(rig.driver, rig.playback, rig.clock), rig.playback,
                            T_NS, rig.clock, ring=rig.ring)
    pb = rig.run().playback
    assert {w - s for w, s in zip(pb.write_ns, pb.stamp_ns)} == {3_000}
    assert [t for t, _ in rig.writes[:5]] == [k * T_NS + 3_000 for k in range(5)]


def test_playback_refuses_setpoints_and_an_empty_excitation():
    with pytest.raises(ValueError, match="empty"):
        Playback([], IdealClock(), safe_voltage=0.0, safe_ramp_rate=1.0, sample_timeout=1.0,
                 start_timeout=1.0)
    pb = Playback([1.0], IdealClock(), safe_voltage=0.0, safe_ramp_rate=1.0, sample_timeout=1.0,
                  start_timeout=1.0)
    with pytest.raises(ValueError, match="open loop"):
        pb.accept(object())
    assert not math.isfinite(pb.x_d) and pb.ctrl.enabled is False and pb.ctrl.terms() == {}


def dead_time(cmd, n: int):
    """The commands held from the grid plus their median delay inside the interval (each row's
    command from its interval's start plus that dead time): the assumption before this one."""
    from piezo_control.identification.model import Commands
    held = np.searchsorted(cmd.k, np.arange(n), side="right") - 1
    return Commands.at(cmd.v[np.maximum(held, 0)], np.median(cmd.inside))


def starved(seed: int, n: int) -> np.ndarray:
    """A host that starves the loop, tick by tick (ns late), seeded: every tick wakes a random
    0..200 us late (the jitter of a real clock's wake-ups), 0.5 % of them 0.5..12 ms late, and
    one burst of 100 ticks 1..4 ms late each (from tick 3000)."""
    rng = np.random.default_rng(seed)
    plan = rng.uniform(0.0, 200e3, n)
    late = rng.random(n) < 0.005
    plan[late] = rng.uniform(0.5e6, 12e6, late.sum())
    plan[3000:3100] = rng.uniform(1e6, 4e6, 100)
    return plan


def test_the_model_at_the_recorded_instants_is_the_stage_through_a_starved_loop(tmp_path):
    """A stage without noise, disturbances or converter steps, driven through the loop of a
    starved host (:func:`starved`): each command takes effect at its own instant inside its
    interval, 217 of 2812 grid samples are not read. The model with the stage's own
    parameters, driven by the commands from their recorded instants, is every reading to
    1.7e-14 m; from the grid plus the median delay (a dead time, the representation before this
    one) it misses by 0.35 um."""
    from piezo_control.identification.model import Model, Simulator
    quiet = {"v_dn_amplitudes": [0.0, 0.0], "v_dn_noise_std": 0.0, "sensor_noise_std": 0.0,
             "adc_bits": 32, "dac_bits": 32, "sensor_min": -50e-6, "sensor_max": 50e-6}
    v_ref = excitation()
    plan = starved(5, len(v_ref) + 2000)
    rig = Rig(tmp_path, v_ref, plant=quiet,
              before=lambda k, rig: rig.clock.stall(int(plan[rig.loop.ticks]))).run()
    t, v, x, cmd = rig.record.response(T_NS)
    read = np.isfinite(x)
    assert rig.loop.skipped == len(x) - read.sum() > 100 and len(cmd.inside) > 0.9 * len(v_ref)
    st = rig.cfg.stage
    true = Model(st.m, st.b, st.k, st.bw_a, st.bw_beta, st.bw_gamma, st.v_dc)
    tau = 1 / (2 * math.pi * st.amp_bandwidth_hz)
    y = Simulator(v, T_NS * 1e-9, x[0], tau, commands=cmd)(true)
    assert np.max(np.abs(y - x)[read]) < 1e-13
    y = Simulator(v, T_NS * 1e-9, x[0], tau, commands=dead_time(cmd, len(v)))(true)
    assert np.max(np.abs(y - x)[read]) > 0.2e-6


def test_a_starved_clock_is_identified_as_well_as_lockstep(tmp_path):
    """The paper's stage (noise and disturbances) through the loop of a starved host
    (:func:`starved`, 830 of 5875 grid samples not read): fitted at the recorded instants
    (``fit(commands=...)``, as the node does) m, b, k and a are +0.16 %, +0.03 %, +0.0002 % and
    +0.03 % off the stage's (lockstep on this short excitation: +0.75 %, +0.81 %, +0.70 %,
    -1.8 %). The representation before this one, each command held from the grid instant
    nearest its effect plus the median delay as a dead time, gave m +4.3 %, k +1.4 % on this
    run; the dead time alone (no rounding) gives m -4.5 %. (Two fits of 5000 samples: a few
    seconds.)"""
    from piezo_control.identification.model import Model
    from piezo_control.identification.pipeline import fit_response
    v_ref = excitation(chirp_s=0.75, binary_s=0.1)
    plan = starved(5, len(v_ref) + 2000)
    rig = Rig(tmp_path, v_ref,
              before=lambda k, rig: rig.clock.stall(int(plan[rig.loop.ticks]))).run()
    t, v, x, cmd = rig.record.response(T_NS)
    assert np.isnan(x).sum() == rig.loop.skipped == 830
    st = rig.cfg.stage
    true = Model(st.m, st.b, st.k, st.bw_a, st.bw_beta, st.bw_gamma, st.v_dc)
    tau = 1 / (2 * math.pi * 5000)
    got = fit_response(t, v, x, tau=tau, commands=cmd, profile=False).model
    err = {n: getattr(got, n) / getattr(true, n) - 1 for n in ("m", "b", "k", "a")}
    assert all(abs(e) < 2e-3 for e in err.values()), err
    dead = fit_response(t, v, x, tau=tau, commands=dead_time(cmd, len(v)), profile=False).model
    assert dead.m / true.m - 1 < -0.03
