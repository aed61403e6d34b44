"""The ``identify`` node against the simulated plant node: excitation over ROS, bag, YAML."""

import os
import signal

import numpy as np
import pytest
import yaml

from conftest import lockstep_args
from piezo_control.identification.data import load_response
from piezo_control.identification.fit import fit
from piezo_control.identification.pipeline import fit_response
from piezo_control.identification.schema import IDENTIFY
from piezo_sim.core.loop import open_loop
from piezo_sim.core.plant import StageParams
from piezo_sim.graph.commands import axis_config

CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "config",
                      "paper.yaml")
SECTION = "/**/robust_adaptive_controller"


def test_identify_node_lockstep_writes_bag_and_yaml(node_procs, tmp_path):
    plant = node_procs("piezo_sim.nodes.plant", "--ros-args", "--params-file", CONFIG,
                       "-p", "use_sim_time:=true", *sum((["-p", a] for a in
                                                         lockstep_args("piezo_plant")), []))
    bag, params, fig = tmp_path / "bag", tmp_path / "id.yaml", tmp_path / "id"
    short = {"n_random": 2, "n_starts": 0, "loops": 1, "chirp_s": 0.75, "binary_s": 0.1}
    ident = node_procs("piezo_control.nodes.identify", "--ros-args", "-p", "use_sim_time:=true",
                       "-p", f"output:={bag}", "-p", f"params_file:={params}",
                       "-p", f"figures:={fig}", *sum((["-p", f"{k}:={v}"] for k, v in
                                                      short.items()), []))
    # (a short excitation, 4770 + 25 + 250 = 5045 samples, and the smallest gain search, the
    # best feasible of four candidates without a coordinate search: the node passes the budget
    # on and writes what the search found; the search itself is tested in process,
    # test_tune_identified.py)
    code = ident.wait_exit(540)
    plant.proc.kill()
    assert code == 0, open(ident.err_path).read()[-2000:]
    doc = yaml.safe_load(open(params))
    k_hat = doc[SECTION]["ros__parameters"]["k_hat"]
    assert abs(k_hat / StageParams().k - 1) < 0.001
    assert os.path.getsize(f"{fig}_response.png") > 0 and os.path.getsize(f"{fig}_loop.png") > 0
    # the bag holds the run: the offline fit of it gives the same stiffness
    t, v, x, cmd = load_response(str(bag))
    assert not cmd.s.any()           # over the topics: each command at its sample
    # and it is the in-process open-loop run of the same excitation on the same stage, bit for
    # bit (so identifying in process, as bench.identify does, is identifying through the graph)
    v_ref = IDENTIFY.build(IDENTIFY.validate(short)).excitation
    _, _, x_ref = open_loop(axis_config(CONFIG).stage, v_ref)
    assert len(x) == len(v_ref) and list(v) == [float(u) for u in v_ref]
    assert list(x) == list(x_ref)
    tau = 1 / (2 * np.pi * 5000)
    assert len(t) >= 5045
    assert fit_response(t, v, x, tau=tau, profile=False).model.k == pytest.approx(k_hat, rel=1e-9)
    # the readings the sensor clipped at rest (the stage at -1 um, the sensor from 0) are left
    # out: fitted with them, k is 0.66 % off
    assert abs(fit(t, v, x, tau=tau, profile=False).model.k / k_hat - 1) > 0.005


def test_refused_excitation_exits_2_before_publishing(node_procs, ros_probe, tmp_path):
    from std_msgs.msg import Float64
    got = []
    ros_probe.node.create_subscription(Float64, "/voltage", got.append, 10)
    ident = node_procs("piezo_control.nodes.identify", "--ros-args", "-p", "v_hi:=90.0",
                       "-p", f"output:={tmp_path / 'bag'}",
                       "-p", f"params_file:={tmp_path / 'id.yaml'}")
    assert ident.wait_exit(60) == 2
    err = open(ident.err_path).read()
    assert "excitation refused" in err and "Traceback" not in err
    ros_probe.spin_for(0.5)
    assert got == [] and not (tmp_path / "id.yaml").exists() and not (tmp_path / "bag").exists()


def test_bag_without_topics_exits_2(tmp_path, capsys):
    from piezo_control.nodes.identify import main
    os.makedirs(tmp_path / "empty")
    assert main(["--bag", str(tmp_path / "empty"), "--params-file",
                 str(tmp_path / "id.yaml")]) == 2
    assert "identify:" in capsys.readouterr().err and not (tmp_path / "id.yaml").exists()


def test_identify_through_the_sim_stage_driver_in_real_time(node_procs, tmp_path):
    """The excitation in the real-time loop of the identify process itself, the stage's
    parameters on its piezo_plant parameter node from the same params file; a real-time run,
    so the figures are only bounded (the exact equality with lockstep is
    test_identify_loop.py's, under an ideal clock)."""
    bag, params = tmp_path / "bag", tmp_path / "id.yaml"
    # (lockstep tuning: a real-time fit is a little off, and the smallest search may then find
    # no set that holds under the timing model; that search is test_tune_identified.py's)
    short = {"n_random": 2, "n_starts": 0, "loops": 1, "chirp_s": 0.75, "binary_s": 0.1,
             "timing_model": "none"}
    ident = node_procs("piezo_control.nodes.identify", "--ros-args", "--params-file", CONFIG,
                       "-p", "stage_driver:=sim", "-p", f"output:={bag}",
                       "-p", f"params_file:={params}", "-p", "figures:=''",
                       *sum((["-p", f"{k}:={v}"] for k, v in short.items()), []))
    code = ident.wait_exit(300)
    err = open(ident.err_path).read()
    assert code == 0, err[-2000:]
    assert "in the real-time loop, stage driver 'sim'" in err and "stage left at 0 V" in err
    k_hat = yaml.safe_load(open(params))[SECTION]["ros__parameters"]["k_hat"]
    assert abs(k_hat / StageParams().k - 1) < 0.05
    # the bag holds every sample of the excitation, each command logged when it was written:
    # `identify --bag` fits what the node fitted (the same grid, the same instants)
    t, v, x, cmd = load_response(str(bag))
    read = np.isfinite(x)
    assert int(read.sum()) == 5045 and len(t) >= 5045 and len(cmd.v) == 5045
    assert np.all((cmd.s >= 0.0) & (cmd.s < 4e-4)) and len(cmd.inside) > 0
    again = fit_response(t, v, x, tau=1 / (2 * 3.141592653589793 * 5000), commands=cmd,
                         profile=False).model
    assert again.k == pytest.approx(k_hat, rel=1e-9)


@pytest.mark.parametrize("args, says", [
    (["-p", "stage_driver:=no_such_driver"], "no stage driver named 'no_such_driver'"),
    (["-p", "stage_driver:=sim", "-p", "use_sim_time:=true"], "use_sim_time must be false"),
    (["--params-file", "FS_FILE"], "5000 Hz here, 2500 Hz on the stage driver"),
    (["-p", "joints:=['x','y']"], "several joints are identified through one stage driver"),
    (["-p", "stage_driver:=sim", "-p", "identify:joints:=['x','y']"],
     "the stage driver one channel"),
])
def test_a_refused_stage_driver_exits_2_before_writing(node_procs, tmp_path, args, says):
    fs_file = tmp_path / "fs.yaml"        # (a -p would reach the driver's node as well)
    fs_file.write_text("/**/identify:\n  ros__parameters:\n    fs: 5000.0\n"
                       "    stage_driver: sim\n")
    args = [str(fs_file) if a == "FS_FILE" else a for a in args]
    ident = node_procs("piezo_control.nodes.identify", "--ros-args", *args,
                       "-p", f"output:={tmp_path / 'bag'}",
                       "-p", f"params_file:={tmp_path / 'id.yaml'}")
    assert ident.wait_exit(60) == 2
    err = open(ident.err_path).read()
    assert says in err and "Traceback" not in err
    assert not (tmp_path / "bag").exists() and not (tmp_path / "id.yaml").exists()


STAGE_XY = {"axes.x.k": 1.6e6, "axes.y.k": 2.4e6, "axes.y.seed": 2}


def test_identify_a_whole_stage_through_one_driver_and_run_it(node_procs, ros_probe, tmp_path):
    """Two axes of the sim driver identified one after another in the identify process's
    real-time loop, one params file, the same offline from the bags; the controller with
    several joints runs on it. A real-time run: the figures are bounded (the exact run, three
    axes, is test_identify_joints.py's)."""
    from sensor_msgs.msg import JointState
    stage = tmp_path / "stage.yaml"       # (the names quoted: to rcl an unquoted y is true)
    axes = "".join(f"    {k}: {v}\n" for k, v in STAGE_XY.items())
    stage.write_text('/**/piezo_plant:\n  ros__parameters:\n    joints: ["x", "y"]\n'
                     + axes + '/**/identify:\n  ros__parameters:\n'
                     '    joints: ["x", "y"]\n    stage_driver: sim\n')
    bags, params = tmp_path / "bags", tmp_path / "xy.yaml"
    # (gains tuned in lockstep only: the file's plumbing; the search under the timing model is
    # test_tune_identified.py's, and the default's through the node the lockstep test's)
    short = {"n_random": 2, "n_starts": 0, "loops": 1, "chirp_s": 0.05, "binary_s": 0.02,
             "step_hold_s": 0.005, "timing_model": "none"}
    ident = node_procs("piezo_control.nodes.identify", "--ros-args", "--params-file", CONFIG,
                       "--params-file", str(stage), "-p", f"output:={bags}",
                       "-p", f"params_file:={params}", "-p", "figures:=''",
                       *sum((["-p", f"{k}:={v}"] for k, v in short.items()), []))
    code = ident.wait_exit(300)
    err = open(ident.err_path).read()
    assert code == 0, err[-2000:]
    assert "joints x, y one after another" in err and "stage left at 0, 0 V" in err
    assert "bags closed: 5190 of 5190 samples" in err
    text = params.read_text()
    assert '    joints: ["x", "y"]\n' in text and text.count("samples at 2500 Hz") == 2
    doc = yaml.safe_load(text)[SECTION]["ros__parameters"]
    for j in "xy":
        assert abs(doc[f"gains.{j}.k_hat"] / STAGE_XY[f"axes.{j}.k"] - 1) < 0.01
        t, v, x, cmd = load_response(str(bags / j))     # each joint's bag, as identify --bag
        assert int(np.isfinite(x).sum()) == len(cmd.v) == 2595
    # the bags give the same file offline, bit for bit
    from piezo_control.nodes.identify import main
    again = tmp_path / "again.yaml"
    assert main(["--bag", str(bags), "--joints", "x,y", "--stage-driver", "sim",
                 "--params-file", str(again), "--figures", "", "--source", "the stage",
                 "--n-random", "2", "--n-starts", "0", "--timing", "none"]) == 0
    assert again.read_text() == text
    # the controller: one loop for the joints, each with its own identified values
    ctrl = node_procs("piezo_control.nodes.controller", "--ros-args", "--params-file", CONFIG,
                      "--params-file", str(stage), "--params-file", str(params),
                      name="controller")
    got = []
    ros_probe.node.create_subscription(JointState, "/position", got.append, 10)
    ros_probe.spin_until(lambda: got, timeout=60, what="the controller's position")
    assert list(got[-1].name) == ["x", "y"]
    names = [f"gains.{j}.k_hat" for j in "xy"]
    assert ros_probe.get_parameters("/robust_adaptive_controller", names) == {
        n: doc[n] for n in names}
    ctrl.send(signal.SIGINT)
    assert ctrl.wait_stopped()[0] == 0
