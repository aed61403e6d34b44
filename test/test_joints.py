"""Several joints in one controller and one loop: the parameter maps (joint_trajectory_
controller's gains.<joint>.*), goals by its rules (partial and foreign joints refused), travel
limits at their edge, a multi-channel driver in any channel order, one channel's fault taking
every joint to the safe state, the sim driver's cross-talk. Under the ideal clock, no ROS."""

import math

import numpy as np
import pytest

from piezo_control.core.cycle import ControlCycle
from piezo_control.core.joint_trajectory import JointTrajectory, Point, Refused, knots_of
from piezo_control.core.joints import JointCycles, cycle_for
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER
from piezo_control.interfaces.messages import BadInput, parse_goal
from piezo_control.realtime.clock import IdealClock
from piezo_control.realtime.driver import Channels, DriverError
from piezo_control.realtime.handover import (HOLD, SAFE_STATE, SAMPLE_FIELDS, SampleRing,
                                             sample_fields)
from piezo_control.realtime.loop import RealtimeLoop, Request
from piezo_sim.core.loop import Config
from piezo_sim.core.schema import PLANT
from piezo_sim.drivers.sim import SimAxes, SimDriver

T_NS = 400_000
XYZ = ("x", "y", "z")


def three(**extra):
    return CONTROLLER.validate({"joints": list(XYZ), "stage_driver": "sim", **extra})


# -- parameters --------------------------------------------------------------------------------

def test_a_joint_missing_from_a_map_takes_the_flat_value_and_a_foreign_joint_is_refused():
    v = three(**{"gains.y.k_p": 7000.0, "k_v": 150.0, "limits.z.position_max": 30e-6})
    assert [CONTROLLER.values_for(v, j)["k_p"] for j in XYZ] == [5000.0, 7000.0, 5000.0]
    assert [CONTROLLER.values_for(v, j)["k_v"] for j in XYZ] == [150.0] * 3
    assert CONTROLLER.values_for(v, "z")["position_max"] == 30e-6
    names = [n for n, _ in CONTROLLER.declared(v)]
    assert "gains.y.k_p" in names and "k_p" not in names and "joints" in names
    with pytest.raises(ParamError, match=r"gains\.w\.k_p=1.0: 'w' is not one of joints"):
        three(**{"gains.w.k_p": 1.0})
    with pytest.raises(ParamError, match=r"gains\.y\.alpha=-1.0: must be > 0"):
        three(**{"gains.y.alpha": -1.0})
    with pytest.raises(ParamError, match="several joints need the real-time loop"):
        CONTROLLER.validate({"joints": ["x", "y"]})
    with pytest.raises(ParamError, match="must be distinct"):
        three(joints=["x", "x"])


def test_one_joint_is_the_one_joint_controller_and_takes_a_map_entry_as_its_flat_value():
    v = CONTROLLER.validate({"gains.piezo.k_p": 6000.0})
    assert v["k_p"] == 6000.0 and CONTROLLER.joints(v) == ("piezo",)
    assert [n for n, _ in CONTROLLER.declared(v)] == [p.name for p in CONTROLLER]
    assert isinstance(cycle_for(CONTROLLER.validate({})), ControlCycle)


# -- goals -------------------------------------------------------------------------------------

class Msg:
    """A trajectory_msgs/JointTrajectory as parse_goal reads it (duck-typed)."""

    class P:
        def __init__(self, pos, t_ns=100_000_000):
            self.positions, self.velocities, self.accelerations = pos, [], []
            self.time_from_start = type("D", (), {"sec": t_ns // 10**9,
                                                  "nanosec": t_ns % 10**9})()

    def __init__(self, names, *points):
        self.joint_names = names
        self.points = [self.P(p) for p in points]
        self.header = type("H", (), {"stamp": type("S", (), {"sec": 0, "nanosec": 0})()})()


def test_a_goal_names_the_joints_in_any_order_and_partial_or_foreign_goals_are_refused():
    goal = parse_goal(Msg(["z", "x", "y"], [3e-6, 1e-6, 2e-6]), XYZ)
    assert {j: t.points[0].x for j, t in goal.items()} == {"x": 1e-6, "y": 2e-6, "z": 3e-6}
    with pytest.raises(BadInput, match="partial goal") as exc:
        parse_goal(Msg(["x", "y"], [1e-6, 2e-6]), XYZ)
    assert "['z']" in exc.value.detail
    assert set(parse_goal(Msg(["x", "y"], [1e-6, 2e-6]), XYZ, allow_partial=True)) == {"x", "y"}
    with pytest.raises(BadInput, match="joints not owned") as exc:
        parse_goal(Msg(["x", "y", "z", "w"], [1e-6, 2e-6, 3e-6, 4e-6]), XYZ)
    assert "['w']" in exc.value.detail
    with pytest.raises(BadInput, match="duplicate joint names"):
        parse_goal(Msg(["x", "x", "y"], [1e-6, 1e-6, 2e-6]), XYZ)


@pytest.mark.parametrize("nm, refused", [(-1, False), (1, True)])
def test_a_setpoint_beyond_the_travel_limits_is_refused_at_the_boundary_plus_one_nm(nm, refused):
    # position_max 45 um: 45 um - 1 nm is taken, 45 um + 1 nm refused with joint, value, limit
    c = JointCycles(three())
    start = JointTrajectory(0, [Point(0, 5e-6)])
    c.accept({j: start for j in XYZ})
    x = 45e-6 + nm * 1e-9
    goal = {"x": JointTrajectory(0, [Point(0, 10e-6)]), "y": JointTrajectory(0, [Point(0, x)]),
            "z": JointTrajectory(0, [Point(0, 20e-6)])}
    if refused:
        with pytest.raises(Refused, match="beyond the travel limits") as exc:
            c.accept(goal)
        assert "joint 'y'" in exc.value.detail and "4.5001e-05" in exc.value.detail
        assert "position_max = 4.5e-05" in exc.value.detail
        # refused whole: x and z keep their references too
        assert [cy.ref.sample(0)[0] for cy in c.cycles] == [5e-6] * 3
    else:
        c.accept(goal)
        assert [cy.ref.sample(0)[0] for cy in c.cycles] == [10e-6, x, 20e-6]
    one = ControlCycle(CONTROLLER.validate({}))
    with pytest.raises(Refused, match="below position_min"):
        one.accept(JointTrajectory(0, [Point(0, 5e-6), Point(10**6, -1e-9)]))


# -- the loop ----------------------------------------------------------------------------------

CFG = Config.from_yaml("config/paper.yaml")
STEPS = 1506


class Rig:
    """The loop of the paper's run for ``joints`` (the driver's channels in ``order``)."""

    def __init__(self, joints=XYZ, order=None, ticks=STEPS, wrap=None, plant=None, **ctrl):
        self.clock = IdealClock(0)
        if len(joints) == 1:
            self.cycle = ControlCycle(CFG.controller_values, origin_ns=None)
            drv = SimDriver(CFG.plant_values, self.clock)
        else:
            cv = CONTROLLER.validate({**CFG.controller_values, "joints": list(joints),
                                      "stage_driver": "sim", **ctrl})
            pv = PLANT.validate({**CFG.plant_values, "joints": list(order or joints),
                                 **(plant or {})})
            self.cycle = JointCycles(cv, origin_ns=None)
            drv = SimDriver(pv, self.clock)
        self.sim = drv
        self.driver = wrap(drv) if wrap else drv
        self.fields = sample_fields(joints if len(joints) > 1 else None)
        self.loop = RealtimeLoop(self.driver, self.cycle, T_NS, self.clock, max_ticks=ticks,
                                 ring=SampleRing(ticks + 16, width=len(self.fields)))
        tr = JointTrajectory(0, knots_of(CFG.trajectory))
        self.loop.post(("setpoint", tr if len(joints) == 1 else {j: tr for j in joints}))

    def run(self):
        self.loop.run()
        rows = self.loop.ring.read(0)[0]
        return rows, {n: i for i, n in enumerate(self.fields)}


def test_three_joints_in_one_loop_are_three_one_joint_loops_bit_for_bit():
    one, c1 = Rig(joints=("piezo",)).run()
    many, c3 = Rig(order=("z", "x", "y")).run()     # the driver's channels in another order
    assert isinstance(Rig().sim, SimAxes)
    for j in XYZ:
        for f in ("x", "v_in", "x_d", "x_true", "flags"):
            assert np.array_equal(one[:, c1[f]], many[:, c3[f"{j}.{f}"]]), (j, f)
    assert np.array_equal(one[:, :3], many[:, :3])        # stamps and the law's time


def test_per_joint_gains_reach_their_joint_only():
    rows, col = Rig(ticks=400, **{"gains.y.k_p": 0.0}).run()
    assert np.array_equal(rows[:, col["x.v_in"]], rows[:, col["z.v_in"]])
    assert not np.array_equal(rows[:, col["x.v_in"]], rows[:, col["y.v_in"]])


class Faulty:
    """The multi-axis sim whose channel ``bad`` fails from tick ``at`` for ``n`` ticks:
    ``nan`` (no sample on that channel) or ``raise`` (an error naming the channel)."""

    def __init__(self, sim, kind, bad="y", at=200, n=400):
        self.sim, self.kind, self.bad, self.at, self.n = sim, kind, bad, at, n
        self.joints, self.limits = sim.joints, sim.limits
        self.k = 0

    def start(self, now):
        self.sim.start(now)

    def stop(self):
        self.sim.stop()

    def read(self):
        k, self.k = self.k, self.k + 1
        t, xs = self.sim.read()
        if self.at <= k < self.at + self.n:
            if self.kind == "raise":
                err = OSError(5, "Input/output error")
                err.channel = self.bad
                raise err
            xs = list(xs)
            xs[self.joints.index(self.bad)] = math.nan
        return t, xs

    def write(self, vs):
        self.sim.write(vs)

    def true_position(self):
        return self.sim.true_position()


@pytest.mark.parametrize("kind", ["nan", "raise"])
def test_a_fault_on_channel_y_takes_x_y_and_z_to_the_safe_state(kind):
    rig = Rig(ticks=900, wrap=lambda s: Faulty(s, kind), safe_timeout=0.02)
    rows, col = rig.run()
    flags = {j: rows[:, col[f"{j}.flags"]].astype(int) for j in XYZ}
    if kind == "raise":       # every joint at once, the error naming the channel
        first = {j: 200 for j in XYZ}
        assert "stage driver read failed (channel y): OSError" in rig.loop.error
    else:                     # y holds, enters the safe state after safe_timeout, x, z with it
        assert all(flags["y"][211:260] & HOLD) and not any(flags["x"][200:240] & HOLD)
        first = {j: int(np.argmax(flags[j] & SAFE_STATE)) for j in XYZ}
        assert first["y"] in (249, 250, 251) and first["x"] == first["z"] == first["y"]
    for j in XYZ:
        assert all(flags[j][first[j]:600] & SAFE_STATE), j
        v = rows[:, col[f"{j}.v_in"]]
        steps = np.diff(v[first[j]:600])
        assert np.all(steps <= 1e-12) and np.all(np.isfinite(v))     # a ramp down, no kick
    # back: every joint leaves the safe state when channel y does
    assert not any(flags[j][605] & SAFE_STATE for j in XYZ)


def test_a_position_beyond_the_travel_limits_for_the_timeout_latches_the_safe_state():
    # position_max 20 um on x: the paper's move to 35 um drives x past it; 10 ms later (25
    # ticks) every joint ramps, latched until ~/reset
    rig = Rig(ticks=700)
    rig.loop.post(("setpoint", {j: JointTrajectory(0, [Point(0, 5e-6), Point(200_000_000,
                                                                              30e-6)])
                                for j in XYZ}))
    # then the limit, as a parameter change between the same two ticks: the goal was taken
    values = CONTROLLER.validate({**CFG.controller_values, "joints": list(XYZ),
                                  "stage_driver": "sim", "limits.x.position_max": 20e-6})
    rig.loop.post(Request("call", ("apply", (values, {"limits.x.position_max": 20e-6}, False,
                                             False))))
    rows, col = rig.run()
    x = rows[:, col["x.x"]]
    over = int(np.argmax(x > 20e-6))
    flags = rows[:, col["x.flags"]].astype(int)
    safe = int(np.argmax(flags & SAFE_STATE))
    assert over > 0 and safe - over in (26, 27)
    assert all(rows[safe:, col["z.flags"]].astype(int) & SAFE_STATE)
    assert rig.cycle.cycles[0].travel_fault
    assert "beyond the travel limit" in " ".join(t for _, t in rig.loop.logs._q)
    assert "travel-limit fault cleared" in rig.cycle.reset()


def test_a_one_channel_driver_drives_one_joint_and_cannot_drive_three():
    sim = SimDriver(CFG.plant_values, IdealClock(0))
    io = Channels(sim, ("",))
    sim.start(0)
    t, xs = io.read()
    assert t == 0 and xs == [sim.stage.measure()] or len(xs) == 1
    with pytest.raises(DriverError, match="the controller has 3 joints"):
        Channels(sim, XYZ)
    axes = SimDriver(PLANT.validate({"joints": ["x", "y"]}), IdealClock(0))
    with pytest.raises(DriverError, match=r"channels \['x', 'y'\] are not the controller's"):
        Channels(axes, XYZ)


def test_cross_talk_adds_the_other_axes_displacement_to_each_axis():
    # coupling 2 % of x on y: y, commanded to stay at 5 um, shows 2 % of x's 30 um move
    c = [0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0]
    rig = Rig(ticks=900, plant={"coupling": c})
    rig.loop.post(("setpoint", {"x": JointTrajectory(0, [Point(0, 5e-6), Point(100_000_000,
                                                                               35e-6)]),
                                "y": JointTrajectory(0, [Point(0, 5e-6)]),
                                "z": JointTrajectory(0, [Point(0, 5e-6)])}))
    sim = rig.sim
    rows, col = rig.run()
    own = [a.stage.x for a in sim.axes]
    assert sim.true_position()[1] == pytest.approx(own[1] + 0.02 * own[0], rel=1e-12)
    with pytest.raises(ParamError, match="diagonal must be 0"):
        PLANT.validate({"joints": ["x", "y"], "coupling": [0.1, 0.0, 0.0, 0.0]})
    with pytest.raises(ParamError, match="2 x 2 = 4 elements"):
        PLANT.validate({"joints": ["x", "y"], "coupling": [0.0, 0.1]})
