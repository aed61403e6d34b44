"""The preflight (piezo_control.realtime.check; its measurement, piezo_control.realtime.measure)
and the host reader it shares with the benchmarks (piezo_control.realtime.host): the verdict at
its thresholds, the one change it advises, steal and other work from /proc/stat text, the CLI's
exit codes, a refused FIFO (said in one line, and the check runs on), and one short real run. No
timing is asserted: a real run's figures are the host's luck, only their shape and the verdict's
consistency are checked."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from piezo_control.realtime import check, host, measure

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHORT = ["--seconds", "0.3", "--model-seconds", "0.6"]     # one cycle of the pattern


# --- the verdict at its thresholds ---------------------------------------------------------------

@pytest.mark.parametrize("within, motion_um, rest_um, expected", [
    (0.998, 1.0, 0.06, check.READY),            # every figure on its ready limit
    (1.0, 0.449, 0.022, check.READY),           # lockstep's figures
    (0.9979, 1.0, 0.06, check.MARGINAL),        # 99.79 % within a period
    (0.999, 1.01, 0.03, check.MARGINAL),
    (0.999, 0.5, 0.061, check.MARGINAL),
    (0.98, 1.5, 0.1, check.MARGINAL),           # every figure on its marginal limit
    (0.9799, 0.5, 0.03, check.NOT_READY),
    (0.999, 1.51, 0.03, check.NOT_READY),
    (0.999, 0.5, 0.101, check.NOT_READY),
    (0.999, math.nan, 0.03, check.NOT_READY),   # a figure not measured meets nothing
])
def test_the_verdict_is_the_best_whose_thresholds_all_hold(within, motion_um, rest_um,
                                                           expected):
    v, misses = check.verdict(within, motion_um * 1e-6, rest_um * 1e-6)
    assert v == expected
    assert (misses == []) == (expected == check.READY)


def test_the_verdict_names_what_keeps_it_from_ready():
    v, misses = check.verdict(0.9979, 1.2e-6, 0.03e-6)
    assert v == check.MARGINAL
    assert misses == ["motion max 1.2 um > 1 um", "ticks within a period 99.79 % < 99.80 %"]
    assert check.EXIT == {check.READY: 0, check.MARGINAL: 1, check.NOT_READY: 2}


# --- the one change most likely to help ----------------------------------------------------------

def doc(verdict=check.MARGINAL, fifo=(50, True), cpus=(), work_us=30.0, steal=0.0,
        other=0.1, rt=False, isolated="", allowed=(0, 1)):
    return {"verdict": verdict, "fs": 2500.0,
            "scheduling": {"fifo": {"asked": fifo[0], "granted": fifo[1]},
                           "affinity": {"asked": list(cpus), "granted": True}},
            "lateness": {"work_p50_us": work_us},
            "host": {"steal": steal, "other_cores": other},
            "kernel": {"preempt_rt": rt, "version": "#1 SMP PREEMPT_DYNAMIC", "isolated":
                       isolated, "allowed": list(allowed)}}


def test_the_advice_takes_the_first_cause_in_its_order():
    assert check.advice(doc(verdict=check.READY, fifo=(50, False))) is None
    # FIFO refused comes first, whatever else is wrong
    assert "SCHED_FIFO" in check.advice(doc(fifo=(50, False), steal=0.1, work_us=300.0))
    # FIFO not asked is no refusal; the work at more than half the 400 us period is next
    assert check.advice(doc(fifo=(0, False), work_us=201.0)).startswith("a lower fs")
    assert not check.advice(doc(work_us=200.0)).startswith("a lower fs")
    # steal at 2 % and up: a host that does not steal
    assert check.advice(doc(steal=0.02)).startswith("a host that does not steal")
    assert not check.advice(doc(steal=0.0199)).startswith("a host that does not steal")
    # other work of half a CPU and up, the loop not on an isolated CPU: isolate one (the last)
    a = check.advice(doc(other=0.5))
    assert a.startswith("isolate a CPU") and "isolcpus=1" in a and "other work" in a
    # quiet but no PREEMPT_RT kernel
    assert check.advice(doc()).startswith("a PREEMPT_RT kernel")
    # PREEMPT_RT but the loop not pinned to an isolated CPU
    assert check.advice(doc(rt=True, isolated="1")).startswith("isolate a CPU")
    # all of it done: a lower fs
    assert check.advice(doc(rt=True, isolated="1", cpus=[1], other=0.9)).startswith(
        "a lower fs (this one: 2500 Hz)")


def test_isolated_cpu_lists_are_read_as_the_kernel_writes_them():
    assert check._isolated_cpus("2-3,5") == {2, 3, 5}
    assert check._isolated_cpus("") == set() and check._isolated_cpus(None) == set()
    assert check._isolated_cpus("x") == set()


# --- the host: steal and other work from /proc/stat ----------------------------------------------

BEFORE = "cpu  100 0 50 800 10 0 0 40 7 0\ncpu0 50 0 25 400 5 0 0 20 0 0\nintr 1 2 3\n"
AFTER = "cpu  160 0 70 900 10 0 0 60 9 0\ncpu0 80 0 35 450 5 0 0 30 0 0\nintr 1 2 3\n"


def test_steal_and_other_work_come_from_the_aggregate_line_deltas():
    a, b = host.parse_stat(BEFORE), host.parse_stat(AFTER)
    assert a.steal == 40 and a.total == 1000           # guest (7) is in user already: left out
    # 200 jiffies in all: 20 stolen, 60 user + 20 system busy over 2 CPUs
    f = host.between(host.Snapshot(10.0, a, 3.0, 1.0), host.Snapshot(11.0, b, 4.0, 1.3),
                     cores=2)
    assert f["steal"] == pytest.approx(0.10)
    assert f["busy_cores"] == pytest.approx(0.8)
    assert f["own_cores"] == pytest.approx(0.3)
    assert f["other_cores"] == pytest.approx(0.5)
    assert f["idle_share"] == pytest.approx(0.5)                 # 100 idle + 0 iowait of 200
    assert f["load"] == [3.0, 4.0] and f["seconds"] == 1.0
    assert host.describe(f) == ("steal 10.0 %, other work 0.50 CPUs, load average 3.0 -> 4.0")


def test_no_proc_stat_or_no_steal_column_is_unknown_not_zero(tmp_path):
    assert host.parse_stat("intr 1 2\n") is None
    assert host.parse_stat("cpu  1 2 x 4 5 6 7 8\n") is None
    old = host.parse_stat("cpu  100 0 50 800 10 0 0\n")          # a kernel before steal
    assert old.steal is None and old.total == 960
    f = host.between(host.Snapshot(0.0, old, None, None),
                     host.Snapshot(1.0, host.parse_stat("cpu  110 0 50 890 10 0 0\n"), None,
                                   None), cores=1)
    assert f["steal"] is None and f["busy_cores"] == pytest.approx(0.1)
    assert f["other_cores"] is None and host.condition(f) == "unknown"
    assert host.read_stat(str(tmp_path / "no_such_file")) is None
    none = host.between(host.Snapshot(0.0, None, None, 0.0), host.Snapshot(1.0, None, None, 0.5))
    assert none["steal"] is None and none["own_cores"] == 0.5
    assert host.describe(none).startswith("steal unknown, other work unknown, load average "
                                          "unknown")


def test_a_runs_host_is_named_by_its_steal_and_other_work():
    c = host.condition
    assert c({"steal": 0.0199, "other_cores": 0.49}) == "quiet"
    assert c({"steal": 0.02, "other_cores": 0.49}) == "steal"
    assert c({"steal": 0.0, "other_cores": 0.5}) == "loaded"
    assert c({"steal": 0.0, "other_cores": 1.2}, hog=True) == "hog"     # the hog is one CPU
    assert c({"steal": 0.05, "other_cores": 1.2}, hog=True) == "steal"
    assert c({"steal": 0.0, "other_cores": 1.5}, hog=True) == "loaded"
    # CPUs never idle: more work than CPUs, however little of it other_cores can show
    assert c({"steal": 0.0, "other_cores": 0.3, "idle_share": 0.049}) == "loaded"
    assert c({"steal": 0.0, "other_cores": 0.3, "idle_share": 0.05}) == "quiet"
    assert c(None) == "unknown"


def test_the_kernel_facts_come_from_sys(tmp_path):
    rt, iso = tmp_path / "realtime", tmp_path / "isolated"
    rt.write_text("1\n")
    iso.write_text("1\n")
    k = host.kernel(str(rt), str(iso))
    assert k["preempt_rt"] and k["isolated"] == "1" and k["allowed"]
    k = host.kernel(str(tmp_path / "none"), str(tmp_path / "none"))
    assert k["isolated"] is None
    assert k["preempt_rt"] == ("PREEMPT_RT" in os.uname().version)


# --- the errors and the model --------------------------------------------------------------------

def test_errors_take_motion_and_the_second_half_of_each_dwell():
    t = np.arange(40) * 4e-4
    v = np.r_[np.zeros(10), np.full(20, 1e-3), np.zeros(10)]
    a = np.zeros(40)
    x_d = np.zeros(40)
    x = np.zeros(40)
    x[12] = 0.7e-6                  # in motion
    x[38] = 0.05e-6                 # the second half of the last dwell: rest
    x[2] = 5e-6                     # the first half of the first dwell: neither
    x[20] = np.nan                  # no truth: not counted
    e = measure.errors(t, x, x_d, v, a, t_end=1.0)
    assert e["motion_m"] == pytest.approx(0.7e-6) and e["rest_m"] == pytest.approx(0.05e-6)
    assert e["samples"] == 39
    assert measure.errors(t, x, x_d, v, a, t_end=-1.0)["samples"] == 0


def test_the_model_on_time_draws_is_the_on_time_run_and_late_draws_cost():
    on = measure.model(2500.0, [0, 0, 0], 0.6, seeds=(1,))
    assert on["each"][0] == on["on_time"]               # bit for bit: no draw made a tick late
    assert on["on_time"]["motion_m"] == pytest.approx(0.449e-6, abs=0.001e-6)
    late = measure.model(2500.0, [0, 0, 0, 0, 0, 0, 0, 3_000_000], 0.6, seeds=(1, 2))
    assert late["motion_m"] > on["motion_m"] and late["on_time"] == on["on_time"]
    assert late["motion_m"] == max(e["motion_m"] for e in late["each"])


# --- the command ---------------------------------------------------------------------------------

def run_cli(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "piezo_control.realtime.check", *args],
                          capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def test_help_names_the_thresholds_and_bad_arguments_are_one_line_and_exit_2():
    h = run_cli("--help")
    assert h.returncode == 0 and "--seconds" in h.stdout and "99.8 %" in h.stdout
    for bad in (["--seconds", "0"], ["--fs", "-1"], ["--cpus", "one"], ["--priority", "100"],
                ["--driver", "no_such_driver"]):
        p = run_cli(*bad)
        assert p.returncode == 2, (bad, p.stderr)
        assert "Traceback" not in p.stderr and p.stdout == ""
    p = run_cli("--driver", "no_such_driver")
    from piezo_control.realtime.driver import available
    assert p.stderr.strip().splitlines() == [
        "check: no stage driver named 'no_such_driver' (entry-point group "
        f"'piezo_control.stage_drivers'; installed: {', '.join(available())})"]


def test_a_short_real_run_reports_every_figure_and_exits_with_its_verdict():
    p = run_cli(*SHORT, "--json")
    doc = json.loads(p.stdout)
    assert p.returncode == check.EXIT[doc["verdict"]], p.stderr
    lt = doc["lateness"]
    assert lt["ticks"] == 750 and lt["p50_us"] <= lt["p99_us"] <= lt["p999_us"] <= lt["max_us"]
    assert 0 <= lt["over_period"] <= lt["ticks"]
    assert lt["within_share"] == pytest.approx(1 - lt["over_period"] / lt["ticks"])
    s = doc["scheduling"]
    assert s["fifo"]["asked"] == 50 and isinstance(s["fifo"]["granted"], bool)
    assert s["affinity"]["asked"] == [] and s["memory_lock"]["asked"] is True
    h = doc["host"]
    assert set(h) >= {"steal", "other_cores", "load", "condition"}
    e = doc["error"]
    assert e["predicted"]["seeds"] == list(measure.SEEDS) and e["predicted"]["seconds"] > 0.6
    for part in (e["on_time"], e["predicted"], e["this_run"]):
        assert part["motion_m"] > 0 and part["rest_m"] > 0
    j = doc["judged"]
    assert j["motion_m"] == max(e["predicted"]["motion_m"], e["this_run"]["motion_m"])
    assert check.verdict(j["within"], j["motion_m"], j["rest_m"])[0] == doc["verdict"]
    assert (doc["change"] is None) == (doc["verdict"] == check.READY)
    p = run_cli(*SHORT)                                 # the text: one verdict line
    assert [ln for ln in p.stdout.splitlines() if ln.startswith("verdict at 2500 Hz: ")]


def test_a_refused_fifo_is_one_line_and_the_check_runs_on(monkeypatch, capsys):
    def refuse(*_a):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    code = check.main([*SHORT, "--json"])
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert code == check.EXIT[doc["verdict"]]
    fifo = doc["scheduling"]["fifo"]
    assert fifo["asked"] == 50 and fifo["granted"] is False
    said = [ln for ln in err.splitlines() if "SCHED_FIFO" in ln]
    assert len(said) == 1 and "refused" in said[0] and "Traceback" not in err
    assert doc["lateness"]["ticks"] == 750                 # measured all the same
    if doc["verdict"] != check.READY:
        assert "SCHED_FIFO" in doc["change"]
    assert "REFUSED" in check.text(doc)
