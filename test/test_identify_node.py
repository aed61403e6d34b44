"""The ``identify`` node against the simulated plant node: excitation over ROS, bag, YAML."""

import os

import pytest
import yaml

from conftest import lockstep_args
from piezo_control.identification.data import load_response
from piezo_control.identification.fit import fit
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
    assert abs(k_hat / StageParams().k - 1) < 0.02
    assert os.path.getsize(f"{fig}_response.png") > 0 and os.path.getsize(f"{fig}_loop.png") > 0
    # the bag holds the run: the offline fit of it gives the same stiffness
    t, v, x = load_response(str(bag))
    # and it is the in-process open-loop run of the same excitation on the same stage, bit for
    # bit (so identifying in process, as bench.identify does, is identifying through the graph)
    v_ref = IDENTIFY.build(IDENTIFY.validate(short)).excitation
    _, _, x_ref = open_loop(axis_config(CONFIG).stage, v_ref)
    assert len(x) == len(v_ref) and list(v) == [float(u) for u in v_ref]
    assert list(x) == list(x_ref)
    assert len(t) >= 5045 and abs(fit(t, v, x, tau=1 / (2 * 3.141592653589793 * 5000),
                                             profile=False).model.k
                                 / k_hat - 1) < 1e-3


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
