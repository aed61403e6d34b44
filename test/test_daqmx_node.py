"""``stage_driver:=nidaqmx`` in the real nodes: each start failure one line naming NI-DAQmx and
exit 2 for the controller (its driver built in the loop's own process) and for ``identify``;
in real time over the stand-in NI-DAQmx (``piezo_sim.drivers.daqmx_standin``, installed in the
test's processes by a ``sitecustomize`` from ``$PIEZO_DAQMX_STANDIN``, so that NI's nidaqmx runs
unchanged above it): Ctrl-C stops and clears both tasks, a mid-run DAQmx error is the safe state
with ERROR and its code on ``/diagnostics`` and the process alive, and ``identify`` runs its
excitation through the driver and fits the stage. An XYZ stage on the board (three joints, one
loop): a start failure on one channel is one line naming it, exit 2; a fault on channel y is
the safe state with ERROR naming y and the code, and Ctrl-C clears both tasks. The
runtime-missing case is this machine's real nidaqmx without NI-DAQmx. Behaviour only: nothing
here is timed."""

import json
import os
import signal

import pytest
import yaml

pytest.importorskip("nidaqmx", reason="nidaqmx is not installed (the test extra installs it: "
                                      "pip install -e '.[test]')")

from conftest import ROOT, Diagnostics  # noqa: E402
from piezo_sim.drivers.daqmx_standin import ENV  # noqa: E402
from test_safety import CTRL, assert_clean_exit  # noqa: E402

CONTROLLER = "piezo_control.nodes.controller"
IDENTIFY = "piezo_control.nodes.identify"
PAPER = os.path.join(ROOT, "config", "paper.yaml")
SITE = "from piezo_sim.drivers.daqmx_standin import install_from_environment\n" \
       "install_from_environment()\n"


@pytest.fixture
def daq(tmp_path, monkeypatch):
    """``daq(spec)``: the stand-in described by ``spec`` in every process the test starts
    (None: the machine's own nidaqmx); a params file with the driver's section (the paper's
    -20..120 V from a -2..10 V output: amplifier_gain 12) and the journal's path."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITE)
    params = tmp_path / "daq.yaml"
    params.write_text(yaml.safe_dump({"/**/nidaqmx": {"ros__parameters": {
        "amplifier_gain": 12.0}}}))
    journal = tmp_path / "journal"

    def put(spec=None):
        if spec is not None:
            monkeypatch.setenv("PYTHONPATH", str(site) + os.pathsep
                               + os.environ.get("PYTHONPATH", ""))
            monkeypatch.setenv(ENV, json.dumps(dict(spec, journal=str(journal))))
        return str(params), journal
    return put


def calls(journal) -> list:
    """(pid, what, task) of every task call the stand-in saw, in order."""
    if not journal.exists():
        return []
    return [tuple(line.split(" ", 2)) for line in journal.read_text().splitlines()]


def one_line(err: str, says: str) -> str:
    lines = [ln for ln in err.splitlines() if "NI-DAQmx" in ln]
    assert len(lines) == 1 and says in lines[0] and "Traceback" not in err, err
    return lines[0]


FAILURES = [   # (stand-in, parameters, what the line says)
    ({"nidaqmx": "missing"}, {}, "NI-DAQmx: the Python package nidaqmx is not installed"),
    (None, {}, "NI-DAQmx: the NI-DAQmx runtime is not installed on this machine"),
    ({}, {"ai_channel": "Dev9/ai0"}, "NI-DAQmx: no device for the input Dev9/ai0"),
    ({}, {"ai_channel": "Dev1/ai99"}, "NI-DAQmx: no such channel for the input Dev1/ai99"),
    ({}, {"ai_max": 20.0}, "NI-DAQmx refused the input Dev1/ai0 over [-10, 20] V"),
]
IDS = ["no_nidaqmx", "no_runtime", "device", "channel", "range"]


@pytest.mark.real_processes
@pytest.mark.parametrize("spec, values, says", FAILURES, ids=IDS)
def test_the_controller_refuses_each_start_failure_in_one_line_exit_2(node_procs, daq, spec,
                                                                      values, says):
    params, _ = daq(spec)
    with open(params, "a") as fh:    # the driver's own section
        for k, v in values.items():
            fh.write(f"    {k}: {v}\n")
    ctrl = node_procs(CONTROLLER, "--ros-args", "--params-file", params,
                      "-p", "stage_driver:=nidaqmx", name="controller")
    assert ctrl.wait_exit(90) == 2
    line = one_line(ctrl.stderr(), says)
    assert line.startswith(f"{CTRL}: stage driver 'nidaqmx': NI-DAQmx")


@pytest.mark.real_processes
@pytest.mark.parametrize("spec, values, says", FAILURES, ids=IDS)
def test_identify_refuses_each_start_failure_in_one_line_exit_2(node_procs, daq, tmp_path, spec,
                                                                values, says):
    params, _ = daq(spec)
    with open(params, "a") as fh:
        for k, v in values.items():
            fh.write(f"    {k}: {v}\n")
    ident = node_procs(IDENTIFY, "--ros-args", "--params-file", params,
                       "-p", "stage_driver:=nidaqmx", "-p", f"output:={tmp_path / 'bag'}",
                       "-p", f"params_file:={tmp_path / 'id.yaml'}", name="identify")
    assert ident.wait_exit(90) == 2
    line = one_line(ident.stderr(), says)
    assert line.startswith("identify: stage driver 'nidaqmx': NI-DAQmx")
    assert not (tmp_path / "bag").exists() and not (tmp_path / "id.yaml").exists()


def _start(node_procs, params, *more):
    return node_procs(CONTROLLER, "--ros-args", "--params-file", PAPER, "--params-file", params,
                      "-p", "stage_driver:=nidaqmx", "-p", "diagnostics_period:=0.05",
                      "-p", "state_publish_rate:=50.0", *more, name="controller")


def _tasks(journal, what) -> list:
    return [task for _, w, task in calls(journal) if w == what]


@pytest.mark.real_processes
def test_ctrl_c_stops_and_clears_both_tasks_after_the_safe_voltage(node_procs, ros_probe, daq):
    params, journal = daq({})
    diag = Diagnostics(ros_probe)
    ctrl = _start(node_procs, params)
    _, _, v = diag.wait(CTRL, lambda lv, m, v: int(v.get("ticks", 0)) > 500, "ticks", 60)
    assert v["stage_driver"] == "nidaqmx" and v["driver_errors"] == "0"
    assert sorted(_tasks(journal, "start")) == sorted(_tasks(journal, "create"))
    assert _tasks(journal, "stop") == []
    assert_clean_exit(ctrl)                      # SIGINT: exit 0, no traceback
    created = _tasks(journal, "create")
    assert len(created) == 2 and sorted(_tasks(journal, "clear")) == sorted(created)
    assert [w for _, w, _ in calls(journal)][-4:] == ["stop", "clear", "stop", "clear"]
    err = ctrl.stderr()
    assert "NI-DAQmx: PCIe-6323 'Dev1', Dev1/ai0 in, Dev1/ao0 out, hardware-timed single " \
           "point at 2500 Hz" in err and "stage left at 0 V" in err


@pytest.mark.real_processes
def test_a_daqmx_error_mid_run_is_the_safe_state_error_on_diagnostics_and_alive(
        node_procs, ros_probe, daq):
    params, journal = daq({"faults": [{"call": "read", "code": -201003, "at": 1000,
                                       "count": None}]})
    diag = Diagnostics(ros_probe)
    ctrl = _start(node_procs, params)
    # (a loaded host's stalls are an ERROR of their own: the driver's is the one with its code)
    level, message, v = diag.wait(CTRL, lambda lv, m, v: lv == 2 and "-201003" in m,
                                  "ERROR with the DAQmx code", 60)
    assert "NI-DAQmx error -201003 in read" in message, message
    assert v["safe_state"] == "True" and int(v["driver_errors"]) > 0
    assert "-201003" in v["driver_error"]
    assert ctrl.alive()
    assert_clean_exit(ctrl)
    assert ctrl.stderr().count("NI-DAQmx error -201003 in read") == 1    # one line
    assert sorted(_tasks(journal, "clear")) == sorted(_tasks(journal, "create"))


@pytest.mark.real_processes
def test_identify_runs_its_excitation_through_the_driver_and_fits_the_stage(node_procs, daq,
                                                                            tmp_path):
    """In real time over the stand-in (so the figures are only bounded; exact under the ideal
    clock: test_daqmx.py)."""
    params, journal = daq({})
    bag, out = tmp_path / "bag", tmp_path / "id.yaml"
    # (gains tuned in lockstep only: a real-time fit is a little off the paper's stage, and the
    # smallest search may find no set that holds under the timing model: that search is
    # test_tune_identified.py's)
    short = {"n_random": 2, "n_starts": 0, "loops": 1, "chirp_s": 0.75, "binary_s": 0.1,
             "timing_model": "none"}
    ident = node_procs(IDENTIFY, "--ros-args", "--params-file", PAPER, "--params-file", params,
                       "-p", "stage_driver:=nidaqmx", "-p", f"output:={bag}",
                       "-p", f"params_file:={out}", "-p", "figures:=''",
                       *sum((["-p", f"{k}:={v}"] for k, v in short.items()), []),
                       name="identify")
    code = ident.wait_exit(300)
    err = ident.stderr()
    assert code == 0, err[-2000:]
    assert "in the real-time loop, stage driver 'nidaqmx'" in err and "stage left at 0 V" in err
    k_hat = yaml.safe_load(open(out))["/**/robust_adaptive_controller"]["ros__parameters"][
        "k_hat"]
    assert abs(k_hat / 2e6 - 1) < 0.05
    assert sorted(_tasks(journal, "clear")) == sorted(_tasks(journal, "create"))
    assert len(_tasks(journal, "create")) == 2


# --- an XYZ stage on the board -----------------------------------------------------------------

XYZ = ["x", "y", "z"]


def _xyz(params, y_ai="Dev1/ai1") -> None:
    """Three joints in the controller's and the driver's sections of ``params``, the stand-in's
    axes on ai0..2 and ao0..2 and the driver's channels by its map (y's input ``y_ai``), as
    doc/daq.md writes them (the names quoted: rcl reads an unquoted y as true)."""
    with open(params, "a") as fh:
        fh.write("    joints: ['x', 'y', 'z']\n    channels:\n")
        for i, j in enumerate(XYZ):
            ai = y_ai if j == "y" else f"Dev1/ai{i}"
            fh.write(f"      '{j}': {{ai_channel: {ai}, ao_channel: Dev1/ao{i}}}\n")
        fh.write("/**/robust_adaptive_controller:\n  ros__parameters:\n"
                 "    joints: ['x', 'y', 'z']\n")


@pytest.mark.real_processes
def test_xyz_a_start_failure_on_one_channel_is_one_line_naming_it_exit_2(node_procs, daq):
    params, _ = daq({"plant": {"joints": XYZ}})
    _xyz(params, y_ai="Dev1/ai99")
    ctrl = node_procs(CONTROLLER, "--ros-args", "--params-file", params,
                      "-p", "stage_driver:=nidaqmx", name="controller")
    assert ctrl.wait_exit(90) == 2
    line = one_line(ctrl.stderr(), "no such channel for the input Dev1/ai99 (joint y)")
    assert line.startswith(f"{CTRL}: stage driver 'nidaqmx': NI-DAQmx")
    assert line.endswith("set channels.y.ai_channel to a channel the board has (nilsdev, NI MAX)")


@pytest.mark.real_processes
def test_xyz_a_fault_on_channel_y_is_the_safe_state_naming_y_and_ctrl_c_clears_both_tasks(
        node_procs, ros_probe, daq):
    """One controller process, one loop, one AI task and one AO task for x, y and z; DAQmx
    names y's input at read 1000: ERROR on /diagnostics with the code and channel y, every joint
    in the safe state, the process alive; Ctrl-C then stops and clears both tasks."""
    params, journal = daq({"plant": {"joints": XYZ},
                           "faults": [{"call": "read", "code": -201265, "at": 1000,
                                       "count": None, "channel": "Dev1/ai1"}]})
    _xyz(params)
    diag = Diagnostics(ros_probe)
    ctrl = _start(node_procs, params)
    level, message, v = diag.wait(CTRL, lambda lv, m, v: lv == 2 and "-201265" in m,
                                  "ERROR with the DAQmx code", 60)
    assert "stage driver read failed (channel y): DaqmxError: NI-DAQmx error -201265 in read " \
           "(Dev1/ai1)" in message, message
    assert v["safe_state"] == "True" and int(v["driver_errors"]) > 0
    assert ctrl.alive()
    assert_clean_exit(ctrl)                      # SIGINT: exit 0, no traceback
    created = _tasks(journal, "create")
    assert len(created) == 2 and sorted(_tasks(journal, "clear")) == sorted(created)
    assert [w for _, w, _ in calls(journal)][-4:] == ["stop", "clear", "stop", "clear"]
    err = ctrl.stderr()
    assert err.count("NI-DAQmx error -201265 in read") == 1              # one line
    assert "x: Dev1/ai0 in, Dev1/ao0 out; y: Dev1/ai1 in, Dev1/ao1 out; z: Dev1/ai2 in, " \
           "Dev1/ao2 out, hardware-timed single point at 2500 Hz" in err
