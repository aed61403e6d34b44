"""The real-time loop's timing health, deterministically: the loop's counters at their thresholds
under the ideal clock with stalls, the state slot carrying its tick's lateness, the ROS side's
verdicts (rates, a starving host with one log line in and one out, latched stalls that
``reset`` clears) fed synthetic counter sequences with hand-checked numbers, the window after
a late tick that ``analyze`` gives the host, and ``analyze`` of a real-time bag with
``~/samples`` and ``~/state``. One test runs the controller with a driver that stalls itself
(its sleeps, not the host's luck, make the late ticks). Nothing here is timed."""

import math
import textwrap

import numpy as np
import pytest

from piezo_control.analysis import host as host_mod
from piezo_control.core.law import RobustAdaptiveController
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER, STATE_EXTRA_DOCS
from piezo_control.realtime.handover import SAMPLE_FIELDS, Slot, stamps_ns, state_values
from piezo_control.realtime.health import END_SHARE, TimingHealth
from piezo_sim.core.loop import Config
from test_rt_loop import COL, T_NS, Rig
from test_rt_node import lab_path  # noqa: F401  (a fixture: a lab's driver package)

STALL_NS = 10_000_000         # late_tick_error's default
STATE_NAMES = RobustAdaptiveController.TERM_NAMES + tuple(n for n, _, _ in STATE_EXTRA_DOCS)


def stalled_rig(stalls: dict, ticks: int, cfg=None, state_every: int = 50) -> Rig:
    """A :class:`Rig` whose tick ``k`` wakes ``stalls[k]`` ns late; every value the state slot
    takes is kept in ``rig.states``."""
    def before(k, rig):
        if k in stalls:
            rig.clock.stall(stalls[k])
    rig = Rig(cfg, ticks=ticks, before=before)
    rig.loop.stall_ns = STALL_NS
    rig.loop.state_every = state_every
    rig.loop.state = Kept()
    rig.states = rig.loop.state.values
    return rig


class Kept(Slot):
    """A slot that keeps every value it was given."""

    __slots__ = ("values",)

    def __init__(self):
        super().__init__()
        self.values = []

    def set(self, value) -> None:
        self.values.append(value)
        super().set(value)


# --- the loop's counters --------------------------------------------------------------------------

def test_the_loop_counts_late_ticks_and_stalls_strictly_above_their_thresholds():
    # late by exactly one period: on time (it skips the deadline it slept through); a period
    # and 1 ns: late; late_tick_error exactly: late, no stall; 1 ns more: a stall (the keys
    # are deadlines: each stall skips the next late // T of them)
    lates = {50: T_NS, 60: T_NS + 1, 70: STALL_NS, 100: STALL_NS + 1}
    rig = stalled_rig(lates, ticks=130)
    rows = rig.run()
    loop = rig.loop
    assert (loop.late_ticks, loop.stalls) == (3, 1)
    assert loop.skipped == 1 + 1 + 25 + 25          # late // T deadlines each
    assert loop.max_late_ns == STALL_NS + 1
    late_us = rows[:, COL["late_us"]]
    assert late_us[late_us != 0].tolist() == pytest.approx([400.0, 400.001, 10000.0,
                                                            10000.001], abs=1e-9)
    # without a threshold (the loop's default) nothing is a stall
    rig = stalled_rig({80: 3 * STALL_NS}, ticks=130)
    rig.loop.stall_ns = Rig().loop.stall_ns
    rig.run()
    assert (rig.loop.late_ticks, rig.loop.stalls) == (1, 0)


def test_the_state_slot_carries_the_lateness_of_its_tick_and_state_values_packs_it():
    rig = stalled_rig({10: 1_500_000}, ticks=20, state_every=1)
    rows = rig.run()
    assert len(rig.states) == 20
    st = rig.states[10]
    assert st[7] == 1_500_000 and all(s[7] == 0 for i, s in enumerate(rig.states) if i != 10)
    stamp, values = state_values(st)
    assert stamp == stamps_ns(rows)[10]
    assert len(values) == len(STATE_NAMES)           # what ~/state's names label
    named = dict(zip(STATE_NAMES, values))
    assert named["tick_late"] == 1.5e-3 and named["enabled"] == 1.0
    assert named["x"] == rows[10, COL["x"]] and named["sigma"] == st[1][3]


def test_late_tick_error_below_one_period_is_refused():
    values = dict(CONTROLLER.defaults(), late_tick_error=3.9e-4)      # < 1/fs = 0.4 ms
    with pytest.raises(ParamError, match="late_tick_error"):
        CONTROLLER.build(values)
    CONTROLLER.build(dict(values, late_tick_error=4e-4))


# --- the ROS side's verdicts, from counter sequences -------------------------------------------

def readings(late_per_step, step_s=0.1, stalls=None):
    """Counter readings every ``step_s`` of the grid: ``late_per_step[i]`` late ticks in step
    ``i``, each skipping one deadline (so ``ticks + skipped`` is the grid); ``stalls``: the
    loop's stall count at each step (default 0)."""
    per = int(round(step_s * 1e9 / T_NS))
    ticks = late = skipped = 0
    out = []
    for i, n in enumerate(late_per_step):
        late += n
        skipped += n
        ticks += per - n
        out.append((ticks, late, skipped, stalls[i] if stalls else 0))
    return out


def feed(health, seq, worst=0):
    logs = []
    for i, r in enumerate(seq):
        logs += [(i, lv, text) for lv, text in health.update(*r, worst_late_ns=worst)]
    return logs


def test_a_burst_of_late_ticks_is_one_starving_episode_with_a_line_in_and_a_line_out():
    # 3 s quiet, 2 s with one late tick every 0.1 s (10/s), 3 s quiet; warn above 5/s
    h = TimingHealth(T_NS, warn_rate=5.0, stall_ns=STALL_NS)
    seq = readings([0] * 30 + [1] * 20 + [0] * 30)
    logs = feed(h, seq, worst=900_000)
    # the rate over the last second is n/s after the n-th late step: above 5 at the 6th
    # (reading 35, t = 3.6 s); after the burst 10 - m at the m-th quiet step: at or below 2.5
    # at m = 8 (reading 57, t = 5.8 s). The episode counts from the window that showed it
    # (2.6 s): 3.2 s, 20 late ticks, 20 deadlines skipped
    assert [(i, lv) for i, lv, _ in logs] == [(35, "warning"), (57, "info")]
    assert "host starving the real-time loop: 6.0 ticks/s more than a period late, 6.0 " \
           "deadlines/s skipped over the last 1 s (late_tick_warn_rate 5/s)" == logs[0][2]
    assert logs[1][2] == ("host no longer starving the real-time loop after 3.2 s: 20 late "
                          "ticks, 20 deadlines skipped, worst 0.9 ms late")
    assert h.episodes == 1 and not h.starving and h.late_rate == 0.0
    assert h.summary() == (0, "")


def test_a_rate_hovering_at_the_threshold_makes_one_episode_not_one_a_reading():
    h = TimingHealth(T_NS, warn_rate=5.0, stall_ns=STALL_NS)
    # whole seconds alternating 6 and 4 late ticks (one per step for the first n steps of each
    # second): the windowed rate wanders between 4 and 6 /s, never down to 2.5
    pattern = []
    for n in (6, 4) * 5:
        pattern += [1] * n + [0] * (10 - n)
    levels = []
    logs = []
    for i, r in enumerate(readings([0] * 10 + pattern + [0] * 20)):
        logs += [(i, lv) for lv, _ in h.update(*r)]
        levels.append(h.summary()[0])
    assert [lv for _, lv in logs] == ["warning", "info"]
    start, end = logs[0][0], logs[1][0]
    assert all(lv == 1 for lv in levels[start:end]) and levels[end] == 0
    assert h.episodes == 1
    assert END_SHARE == 0.5


def test_nothing_is_judged_before_a_whole_window_and_a_reading_without_ticks_changes_nothing():
    h = TimingHealth(T_NS, warn_rate=5.0, stall_ns=STALL_NS)
    seq = readings([10] * 11)                # 100 late ticks/s; readings from 0.1 s on
    logs = feed(h, seq[:10])                 # 0.1 .. 1.0 s: 0.9 s between the first and last
    assert logs == [] and not h.starving
    assert h.late_rate == pytest.approx(100.0) and h.skip_rate == pytest.approx(100.0)
    assert h.update(*seq[9]) == [] and h.late_rate == pytest.approx(100.0)
    assert [lv for lv, _ in h.update(*seq[10])] == ["warning"]     # a whole second


def test_stalls_latch_an_error_with_one_line_until_reset_and_a_new_stall_latches_again():
    h = TimingHealth(T_NS, warn_rate=5.0, stall_ns=STALL_NS)
    seq = readings([0, 1, 0, 2, 0, 0], stalls=[0, 1, 1, 3, 3, 3])
    logs = feed(h, seq[:1])
    logs += [(1, lv, t) for lv, t in h.update(*seq[1], worst_late_ns=16_000_000)]
    logs += feed(h, seq[2:])
    assert [lv for _, lv, _ in logs] == ["error"]            # one line, not one per stall
    assert logs[0][2] == ("real-time loop stalled: a tick woke more than 10 ms after its "
                          "deadline (late_tick_error); ERROR on /diagnostics until ~/reset")
    assert h.summary() == (2, "3 stalls since the last ~/reset (ticks more than 10 ms late, "
                              "worst 16 ms; ~/reset clears)")
    assert dict(h.values())["stalls"] == 3 and dict(h.values())["stalls_since_reset"] == 3
    assert h.reset() == "3 stalls cleared"
    assert h.summary() == (0, "") and dict(h.values())["stalls"] == 3
    assert h.update(*seq[-1]) == [] and h.summary()[0] == 0
    assert h.reset() == "no stall to clear"
    more = readings([0, 1, 0, 2, 0, 0, 1], stalls=[0, 1, 1, 3, 3, 3, 4])[-1]
    assert [lv for lv, _ in h.update(*more, worst_late_ns=10_500_000)] == ["error"]
    assert h.summary() == (2, "1 stalls since the last ~/reset (ticks more than 10 ms late, "
                              "worst 10.5 ms; ~/reset clears)")


def test_starving_and_latched_stalls_are_one_status_joined_as_diagnostic_updater_joins():
    from piezo_control.ros.diagnostics import ERROR, OK, WARN, merge_summary
    h = TimingHealth(T_NS, warn_rate=5.0, stall_ns=STALL_NS)
    feed(h, readings([2] * 11, stalls=[0] * 10 + [1]), worst=12_000_000)
    level, text = h.summary()
    assert level == 2 and text == (
        "1 stalls since the last ~/reset (ticks more than 10 ms late, worst 12 ms; ~/reset "
        "clears); host starving the real-time loop: 20.0 ticks/s more than a period late, "
        "20.0 deadlines/s skipped over the last 1 s")
    # diagnostic_updater's mergeSummary: the higher level; both not OK: joined; one: alone
    assert merge_summary(OK, "running", level, text) == (ERROR, text)
    assert merge_summary(WARN, "hold", 1, "starving") == (WARN, "hold; starving")
    assert merge_summary(ERROR, "safe state", 0, "") == (ERROR, "safe state")
    assert merge_summary(OK, "running", 0, "") == (OK, "running")


# --- the host's window after a late tick ---------------------------------------------------------

def _extra_error(cfg, at_k, stall_ns, ticks):
    """|error of the stalled run - error of the unstalled one| at the samples both have, and
    their time since the stalled tick's deadline (ns)."""
    def error(stalls):
        rows = stalled_rig(stalls, ticks, cfg).run()
        return dict(zip(stamps_ns(rows).tolist(),
                        (rows[:, COL["x_true"]] - rows[:, COL["x_d"]]).tolist()))
    ref, got = error({}), error({at_k: stall_ns})
    t = np.array(sorted(k for k in got if k in ref and k >= at_k * T_NS))
    return t - at_k * T_NS, np.array([abs(got[k] - ref[k]) for k in t])


@pytest.mark.parametrize("config", ["config/paper.yaml", "config/tuned_law.yaml"])
def test_the_error_of_a_stall_at_peak_velocity_is_over_within_the_default_window(config):
    # one tick 2.5 ms late at the trajectory's peak velocity (0.126 s): what it adds to the
    # error, 10 ms after it on, is below 0.05 um or 10 % of its peak (analysis.host's window)
    cfg = Config.from_yaml(config)
    at = round(0.126 / 4e-4)
    t, extra = _extra_error(cfg, at, 2_500_000, at + 250)
    after = extra[t >= host_mod.DEFAULT_WINDOW_S * 1e9]
    assert len(after) > 200
    assert after.max() <= max(0.05e-6, 0.1 * extra.max())


def test_after_late_takes_the_late_tick_and_the_window_after_it():
    late = np.array([1000, 5000])
    t = np.arange(0, 8000, 500)
    inside = host_mod.after_late(t, late, window_s=2e-6)          # 2000 ns
    assert t[inside].tolist() == [1000, 1500, 2000, 2500, 5000, 5500, 6000, 6500]
    assert not host_mod.after_late(t, np.array([], dtype=np.int64)).any()


def test_a_late_tick_in_a_bag_is_one_more_than_a_period_late_as_the_loop_counts_it():
    from piezo_control.analysis import samples
    col = {n: i for i, n in enumerate(SAMPLE_FIELDS)}
    rows = np.zeros((4, len(SAMPLE_FIELDS)))
    rows[:, col["nanosec"]] = [0, 400_000, 800_000, 1_200_000]
    rows[:, col["late_us"]] = [0.0, 400.0, 400.001, 9000.0]
    assert samples.period_ns(samples.stamps(rows, col)) == T_NS
    assert samples.late_ticks(rows, col, T_NS).tolist() == [800_000, 1_200_000]
    del col["late_us"]
    assert samples.late_ticks(rows, col, T_NS) is None


# --- analyze of a real-time bag --------------------------------------------------------------------

rosbags = pytest.importorskip("rosbags")


def write_realtime_bag(path, rows, states, columns=SAMPLE_FIELDS, state_names=STATE_NAMES,
                       batch=50):
    """A bag as the recorder takes the loop's: ``~/samples`` in batches of ``batch`` rows and
    ``~/state`` (``states``: values of the loop's state slot), as ``loop_shell`` publishes
    them."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cs = w.add_connection("/robust_adaptive_controller/samples",
                              "std_msgs/msg/Float64MultiArray", typestore=ts)
        cst = w.add_connection("/robust_adaptive_controller/state",
                               "sensor_msgs/msg/JointState", typestore=ts)
        dim = T["std_msgs/msg/MultiArrayDimension"]
        for i in range(0, len(rows), batch):
            part = rows[i:i + batch]
            n, m = part.shape
            msg = T["std_msgs/msg/Float64MultiArray"](
                layout=T["std_msgs/msg/MultiArrayLayout"](
                    dim=[dim(label="samples", size=n, stride=n * m),
                         dim(label=",".join(columns), size=m, stride=m)], data_offset=0),
                data=np.ascontiguousarray(part).ravel())
            w.write(cs, i + 1, ts.serialize_cdr(msg, cs.msgtype))
        for j, st in enumerate(states):
            stamp, values = state_values(st)
            sec, nsec = divmod(stamp, 1_000_000_000)
            msg = T["sensor_msgs/msg/JointState"](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=""),
                name=list(state_names), position=np.array(values[:len(state_names)]),
                velocity=np.array([], dtype=float), effort=np.array([], dtype=float))
            w.write(cst, j + 1, ts.serialize_cdr(msg, cst.msgtype))


@pytest.fixture(scope="module")
def realtime_run():
    # the paper's run under the ideal clock, two ticks 1 ms late: one in motion (0.126 s),
    # one at steady state (0.28 s, the second half of the rest at 35 um)
    cfg = Config.from_yaml("config/paper.yaml")
    rig = stalled_rig({315: 1_000_000, 700: 1_000_000}, cfg.default_steps(), cfg)
    return rig.run(), rig.states


def test_analyze_of_a_real_time_bag_separates_the_host_and_draws_sigma_from_state(
        tmp_path, realtime_run):
    from piezo_control.analysis import analyze
    from piezo_control.core.metrics import windows_from_setpoints
    rows, states = realtime_run
    write_realtime_bag(tmp_path / "rt", rows, states)
    data = analyze.load_bag(str(tmp_path / "rt"))
    # ~/state (every 50th tick) gives the terms at its samples, NaN between
    sigma = data.terms["sigma"]
    assert np.isfinite(sigma).sum() == len(states)
    assert sigma[np.isfinite(sigma)].tolist() == [s[1][3] for s in states]
    assert any("controller state at" in n for n in data.notes)
    # the late ticks: each woke 2.5 periods late and read the newest sample, 2 periods on
    late = stamps_ns(rows)[rows[:, COL["late_us"]] > 400.0]
    assert late.tolist() == [317 * T_NS, 702 * T_NS]
    assert data.late_tick_ns.tolist() == late.tolist()
    m = analyze.compute_metrics(data)
    # the window: the late tick's sample and the 24 after it (10 ms at 0.4 ms), whole in
    # motion for the first, in the steady half of the rest for the second
    assert (m["late_ticks"], m["host_samples_motion"], m["host_samples_steady"]) == (2, 25, 25)
    e = np.abs(data.error)
    motion, steady = windows_from_setpoints(data.t, data.x_d_dot, data.x_d_ddot)
    k = np.searchsorted(data.t_ns, late)
    first, second = np.arange(k[0], k[0] + 25), np.arange(k[1], k[1] + 25)
    assert motion[first].all() and steady[second].all()
    assert m["max_abs_error_motion_host_m"] == e[first].max()
    rest = motion.copy()
    rest[first] = False
    assert m["max_abs_error_motion_controller_m"] == e[rest].max()
    assert m["host_share_of_squared_error_motion"] == pytest.approx(
        np.sum(e[first] ** 2) / np.sum(e[motion] ** 2), rel=1e-12)
    assert m["max_abs_error_steady_host_m"] == e[second].max()
    # the whole run's figures are the in-window and out-of-window ones together
    assert m["max_abs_error_motion_m"] == max(m["max_abs_error_motion_host_m"],
                                               m["max_abs_error_motion_controller_m"])
    # Fig. 5: sigma drawn from ~/state (a line, not the note), the host's error in red
    figs = analyze.make_figures(data, host=host_mod.after_late(data.t_ns, data.late_tick_ns))
    ax_sigma, ax_error = figs["fig5"].axes
    assert ax_sigma.lines and not ax_sigma.texts
    assert len(ax_error.get_legend().get_texts()) == 2


def test_analyze_prints_the_host_and_the_controller_and_takes_late_window(
        tmp_path, realtime_run, capsys):
    import json

    from piezo_control.analysis import analyze
    rows, states = realtime_run
    write_realtime_bag(tmp_path / "rt", rows, states)
    out = tmp_path / "out"
    assert analyze.main([str(tmp_path / "rt"), "--out", str(out), "--no-figures",
                         "--late-window", "2"]) == 0
    text = capsys.readouterr().out
    assert ("host vs controller: 2 ticks more than a period late; the host's windows are each "
            "late tick and the 2 ms after it") in text
    assert "  motion: 5 samples in them" in text and "  steady: 5 samples in them" in text
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["host_window_s"] == 0.002 and doc["host_samples_motion"] == 5
    assert analyze.main([str(tmp_path / "rt"), "--late-window", "-1"]) == 2
    assert "--late-window=-1.0: must be >= 0 ms" in capsys.readouterr().err


def test_an_older_real_time_bag_without_lateness_or_tick_late_still_analyses(tmp_path,
                                                                           realtime_run):
    from piezo_control.analysis import analyze
    rows, states = realtime_run
    cols = [i for i, n in enumerate(SAMPLE_FIELDS) if n not in ("late_us", "work_us")]
    write_realtime_bag(tmp_path / "old", rows[:, cols], states,
                       columns=tuple(SAMPLE_FIELDS[i] for i in cols),
                       state_names=STATE_NAMES[:-1])          # ~/state before tick_late
    data = analyze.load_bag(str(tmp_path / "old"))
    assert data.late_tick_ns is None and "tick_late" not in data.terms
    assert np.isfinite(data.terms["sigma"]).sum() == len(states)
    assert any("no tick lateness in ~/samples" in n for n in data.notes)
    m = analyze.compute_metrics(data)
    assert "late_ticks" not in m and math.isfinite(m["max_abs_error_motion_m"])


# --- the controller: a driver that stalls itself --------------------------------------------------

STALLING = textwrap.dedent('''
    import time


    class Driver:
        """Sleeps 20 ms in its reads 2000, 2100, ..., 2400 (five stalls of the loop), and 1 ms
        in every read from 4000 to 6499 (every tick late: the loop starved)."""
        limits = (-20.0, 120.0)

        def __init__(self, values, clock):
            self.clock, self.n = clock, 0

        def start(self, now_ns):
            pass

        def read(self):
            self.n += 1
            if 2000 <= self.n <= 2400 and self.n % 100 == 0:
                time.sleep(0.020)
            elif 4000 <= self.n < 6500:
                time.sleep(0.001)
            return self.clock.now_ns(), 1e-6

        def write(self, v):
            pass

        def stop(self):
            pass
''')


@pytest.mark.real_processes
def test_the_controller_says_stalls_and_starving_on_diagnostics_and_reset_clears_them(
        node_procs, ros_probe, lab_path):
    from std_srvs.srv import Trigger

    from conftest import Diagnostics
    from test_rt_node import loop_node
    from test_safety import CTRL, assert_clean_exit
    lab_path(STALLING, "stalling")
    diag = Diagnostics(ros_probe)
    # the driver's starving makes ~1000 late ticks/s (every tick, 1 ms of work at 0.4 ms);
    # a busy host here adds up to ~160/s: the warn rate sits between, its end (200/s) too
    ctrl = loop_node(node_procs, "stage_driver:=stalling", "late_tick_warn_rate:=400.0")
    level, message, v = diag.wait(CTRL, lambda lv, m, v: int(v.get("stalls", 0)) >= 5,
                                  "five stalls", timeout=60)
    assert level == 2 and "stalls since the last ~/reset (ticks more than 10 ms late" in message
    assert int(v["stalls_since_reset"]) == int(v["stalls"])
    # one line when the error latched, however many stalls came (the host's too)
    assert ctrl.stderr().count("real-time loop stalled") == 1
    resp = ros_probe.call(Trigger, f"/{CTRL}/reset", Trigger.Request())
    assert resp.success and "stalls cleared" in resp.message
    diag.wait(CTRL, lambda lv, m, v: int(v["stalls_since_reset"]) < int(v["stalls"]),
              "the stalls cleared")
    # the starving: WARN while it lasts, one line as an episode starts and one as it ends
    diag.wait(CTRL, lambda lv, m, v: v.get("host_starving") == "True", "starving", timeout=60)
    _, _, v = diag.wait(CTRL, lambda lv, m, v: v.get("host_starving") == "False"
                        and int(v["late_ticks"]) > 2000, "starving over", timeout=60)
    episodes = int(v["starving_episodes"])
    assert_clean_exit(ctrl)
    err = ctrl.stderr()
    starts = err.count("host starving the real-time loop:")
    ends = err.count("host no longer starving the real-time loop")
    assert 1 <= episodes <= 3 and ends >= episodes and starts - ends in (0, 1), err
    assert "stalls, " in err and "Traceback" not in err
