"""The controller node against a fake loop (``conftest.FakeLoop`` in place of the plant and the
trajectory): it takes every point of a setpoint message at its own time, ``~/enable`` false
publishes the safe voltage and enabling again is bumpless, ``~/reset`` starts the law afresh,
and with ``clock_from_position`` its clock is the samples' stamps. The node runs as its own
process (``conftest.node_procs``); bad input and faults are in ``test_safety.py``."""

from __future__ import annotations

import os
import time

import pytest

pytest.importorskip("rclpy")

from conftest import PERIOD_NS, ROOT, FakeLoop  # noqa: E402
from piezo_control.interfaces import names  # noqa: E402

CONFIG = os.path.join(ROOT, "config", "paper.yaml")
CONTROLLER_MOD = "piezo_control.nodes.controller"
CTRL = "/" + names.CONTROLLER

if not os.path.exists(CONFIG):  # pragma: no cover - the lead generates it
    pytest.skip("config/paper.yaml is not there", allow_module_level=True)


def controller(node_procs, *params, sim=True):
    args = ["--ros-args", "--params-file", CONFIG, "-p", f"use_sim_time:={str(sim).lower()}"]
    for p in params:
        args += ["-p", p]
    return node_procs(CONTROLLER_MOD, *args, name="controller")


@pytest.mark.parametrize("sim", [True, False], ids=["sim_time", "real_time"])
def test_the_controller_takes_every_point_of_a_setpoint_message(node_procs, ros_probe, sim):
    """One message with the points of samples 2500..2599 (1, 2, 3, ... um at rest): each
    sample's ~/state shows its own point's x_d (real time: the newest point at or before the
    sample, here the one at its stamp)."""
    # real time: ~/state at every sample (its default is 50 Hz)
    # (the points reach 100 um: beyond the default travel limit of 45 um)
    controller(node_procs, "position_max:=1e-3",
               *(() if sim else ("state_publish_rate:=2500.0",)), sim=sim)
    loop = FakeLoop(ros_probe, sim=sim)
    loop.connect()
    xs = [(i + 1) * 1e-6 for i in range(100)]
    k = 2500
    deadline = time.monotonic() + 30.0
    # a reader that matched late may miss the first messages (volatile): the setpoints go
    # again until a state shows they are in (an accepted copy is refused as a repeat), and
    # the samples go on until three states came
    while len(loop.states) < 3 and time.monotonic() < deadline and k < 2600:
        if not loop.states:
            loop.setpoints(2500, xs)
        loop.position(k, 0.5e-6)
        k += 1
        ros_probe.spin_for(0.1)
    assert len(loop.states) >= 3, "no answers from the controller"
    for s in loop.states:
        assert s["x_d"] == xs[s["t_ns"] // PERIOD_NS - 2500]


def test_enable_false_publishes_the_safe_voltage_and_enabling_is_bumpless(node_procs,
                                                                        ros_probe):
    from std_srvs.srv import SetBool
    controller(node_procs)
    loop = FakeLoop(ros_probe)
    loop.connect()
    v = [loop.sample(k, 5e-6, 6e-6)["v_in"] for k in range(5)]
    assert all(x > 0.0 for x in v)      # 1 um below the setpoint: pushing up
    assert ros_probe.call(SetBool, f"{CTRL}/enable", SetBool.Request(data=False)).success
    off = loop.sample(5, 5e-6, 6e-6)
    assert off["v_in"] == 0.0 and loop.voltages[-1] == 0.0   # the safe voltage, exactly
    assert off["enabled"] == 0.0
    ros_probe.call(SetBool, f"{CTRL}/enable", SetBool.Request(data=True))
    first = loop.sample(6, 5e-6, 6e-6)
    assert abs(first["v_in"] - 0.0) < 1e-9   # continues from the applied safe voltage (bumpless)
    assert first["enabled"] == 1.0
    assert loop.sample(7, 5e-6, 6e-6)["v_in"] > 1e-3        # and the law drives again


def test_reset_sets_phi_hat_back_to_phi_hat_0(node_procs, ros_probe):
    from std_srvs.srv import Trigger
    controller(node_procs)
    loop = FakeLoop(ros_probe)
    loop.connect()
    for k in range(5):
        last = loop.sample(k, 5e-6, 6e-6)
    assert last["phi_hat_dc"] != 0.0            # adapting (x_d != 0, sigma != 0)
    assert ros_probe.call(Trigger, f"{CTRL}/reset", Trigger.Request()).success
    s = loop.sample(5, 5e-6, 6e-6)              # a first update again: no adaptation
    assert [s[n] for n in ("phi_hat_m", "phi_hat_b", "phi_hat_k", "phi_hat_dc")] == \
        [0.0, 0.0, 0.0, 0.0]
    assert s["x_dot_hat"] == 0.0                # estimator history cleared too


def test_clock_from_position_the_controller_takes_its_time_from_the_samples(node_procs,
                                                                          ros_probe):
    """No /clock reader; the node clock (its /diagnostics stamp) is the last sample's stamp."""
    from diagnostic_msgs.msg import DiagnosticArray
    controller(node_procs, "clock_from_position:=true", "diagnostics_period:=0.05")
    stamps = []

    def on(msg):
        if any(st.name.endswith(names.CONTROLLER) for st in msg.status):
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
    ros_probe.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on, 10)
    loop = FakeLoop(ros_probe)
    loop.connect()
    # rclpy's time source creates its /clock reader with the node (use_sim_time) and the
    # controller detaches it at start: the graph may show it for a moment, then never again
    ros_probe.wait_for_node(names.CONTROLLER)

    def readers():
        return [t for t, _ in ros_probe.node.get_subscriber_names_and_types_by_node(
            names.CONTROLLER, "/")]
    ros_probe.spin_until(lambda: "/" + names.POSITION in readers()
                         and names.CLOCK not in readers(), what="its readers without /clock")
    for k in (2500, 2501):                   # 1.0 s and 1.0004 s of simulated time
        loop.sample(k, 5e-6, 6e-6)
    # a report sent before sample 2501 may still arrive after its answer (another topic):
    # wait for one stamped with sample 2501, and no report may carry any other time
    ros_probe.spin_until(lambda: 2501 * PERIOD_NS in stamps,
                         what="a report stamped with the last sample")
    assert set(stamps) <= {0, 2500 * PERIOD_NS, 2501 * PERIOD_NS}, stamps
