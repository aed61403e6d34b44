"""The parameter schemas of the controller and trajectory nodes (``params.Schema``).

Defaults and single-value bounds come from the core classes themselves (``Gains()`` and
``law.GAIN_BOUNDS`` for the paper's law, ``pid.pid_params()`` for the PID,
``trajectory.DEFAULTS`` for the Fig. 3 trajectory), so each is written exactly once; the
schema adds descriptions, units and the node-level parameters. No ROS import.
"""

from __future__ import annotations

from typing import Any, Mapping

from piezo_control.core.law import GAIN_BOUNDS, SWITCHING, Gains, RobustAdaptiveController
from piezo_control.core.params import JointMap, Param, ParamError, Schema
from piezo_control.core.pid import Pid, pid_gains_from, pid_params
from piezo_control.core.rules import NONNEGATIVE, POSITIVE
from piezo_control.core.trajectory import DEFAULTS as TRAJ, Trajectory
from piezo_control.core.velocity import VELOCITY_ESTIMATORS

_G = Gains()

QOS_RELIABILITY = ("reliable", "best_effort")

# Node-level parameters every node of the loop shares (same names, same meaning).
def common_params(default_qos: str = "reliable") -> list:
    """``joint_name``, ``fs``, QoS and diagnostics parameters shared by all nodes of one axis."""
    return [
        Param("joint_name", "piezo", "joint name in JointState/JointTrajectory messages; "
              "messages for another joint are ignored", read_only=True),
        Param("fs", 2500.0, "sample rate of the loop", "Hz", **POSITIVE,
              high=100000.0, read_only=True),
        Param("qos_reliability", default_qos, "reliability of the loop topics (position, voltage, "
              "setpoint); 'reliable' with depth 1 still gives the newest sample and lets "
              "default-QoS tools (echo, bag) connect", choices=QOS_RELIABILITY, read_only=True),
        Param("qos_depth", 1, "history depth (KEEP_LAST) of the loop topics; 1 = newest sample "
              "only, no backlog", low=1, high=1000, read_only=True),
        Param("diagnostics_period", 1.0, "period of /diagnostics", "s", low=0.01, high=60.0,
              read_only=True),
    ]


def _gain(name: str, description: str, unit: str = "", **rules) -> Param:
    """The parameter of the ``Gains`` field ``name``: its default, and its bound from
    ``GAIN_BOUNDS`` (the one statement of it)."""
    return Param(name, getattr(_G, name), description, unit, **GAIN_BOUNDS.get(name, {}),
                 **rules)


def realtime_params(loop: bool = False) -> list:
    """``thread_priority`` and ``cpu_affinity``, as ros2_control's controller_manager has them
    (``loop``: the controller's, which apply to its real-time loop thread alone when it runs
    one)."""
    whose = ("the real-time loop's thread with a stage_driver (that thread only), the "
             "process's otherwise" if loop else "the process")
    return [
        Param("thread_priority", 0, f"real time: SCHED_FIFO priority of {whose} (1..99); 0 "
              "leaves the scheduler alone. Refused with one log line where the system does not "
              "permit it", low=0, high=99, read_only=True),
        Param("cpu_affinity", "", f"real time: CPUs to pin {whose} to, comma-separated "
              "(e.g. '1'); empty: all. Refused with one log line where not permitted",
              read_only=True),
    ]


def loop_params() -> list:
    """The controller's real-time loop (``stage_driver`` set): ``piezo_control.realtime``."""
    return [
        Param("stage_driver", "", "'' : the loop closes over the position and voltage topics (a "
              "plant in another process, lockstep); a name: run read -> update -> write in a "
              "real-time thread of this process with that stage driver (Python entry-point "
              "group piezo_control.stage_drivers; 'sim': the simulated stage, its parameters "
              "on a piezo_plant parameter node beside the controller)", read_only=True),
        Param("loop_process", True, "stage_driver: run the loop in a process of its own, its "
              "samples in shared memory (it then shares no interpreter lock with the ROS "
              "side: a callback cannot make a tick late); false: a thread of this process",
              read_only=True),
        Param("lock_memory", False, "stage_driver: lock the process's memory (mlockall), as "
              "ros2_control's lock_memory; refused with one log line where not permitted",
              read_only=True),
        Param("spin_before_deadline", 0.0, "stage_driver: the loop thread sleeps until this "
              "long before each deadline and spins the rest (a tighter tick for a core's worth "
              "of CPU)", "s", low=0.0, high=0.01, read_only=True),
        Param("loop_publish_rate", 50.0, "stage_driver: rate of the live views position and "
              "voltage (the newest sample) and of the ~/samples batches (every sample since "
              "the last batch, for the record)", "Hz", low=1.0, high=1000.0, read_only=True),
        Param("record_samples", True, "stage_driver: publish every sample on ~/samples "
              "(std_msgs/Float64MultiArray, one row per sample, the columns of "
              "piezo_control.realtime.handover.SAMPLE_FIELDS)", read_only=True),
        Param("late_tick_warn_rate", 5.0, "stage_driver: the host is starving the loop -- "
              "WARN on /diagnostics, one log line as it starts and one as it ends -- while more "
              "ticks than this per second wake more than a period after their deadline, over "
              "the last second of the loop's grid; it ends when that rate falls to half of "
              "this. 5/s is 0.2 % of the ticks at 2.5 kHz, what the quiet-host goal allows "
              "(BENCHMARKS.md: ticks within one period >= 99.8 %)", "1/s", low=0.0,
              low_open=True, read_only=True),
        Param("late_tick_error", 0.01, "stage_driver: a tick that wakes later than this after "
              "its deadline is a stall: counted (stalls on /diagnostics) and ERROR on "
              "/diagnostics from then until ~/reset, as PR2's EtherCAT driver latches its late "
              "cycles. The default is 2.5 sensor_timeouts (a tick later than sensor_timeout is "
              "already a hold) and above the longest ticks of the quiet-host runs of "
              "BENCHMARKS.md. At least 1/fs", "s", low=0.0, low_open=True, high=10.0,
              read_only=True),
    ]


def _gain_params() -> list:
    return [
        _gain("k_p", "proportional gain, eq. 18/46", "V/m"),
        _gain("k_v", "derivative gain, eq. 18/46", "V s/m"),
        _gain("K_inv", "diagonal of the adaptation gain K^-1 for [m*, b, k, v_dc], eq. 13",
              "V s^4/m^3, V s^2/m^3, V/m^3, V/m", length=4),
        _gain("epsilon", "epsilon of the special function rho, eq. 3", "m"),
        _gain("alpha", "alpha of the switching function sigma, eq. 14", "m/s"),
        _gain("m_eq", "m_eq of eqs. 7 and 18/46", "V s^2/m"),
        _gain("boundary_layer", "boundary layer thickness Delta, eq. 45", "m/s"),
        _gain("delta_v_hd", "bound on hysteresis + disturbance, eq. 16", "V"),
        _gain("epsilon_robust", "positive scalar epsilon of eq. 20", "V"),
        _gain("d", "robust gain, must be >= delta_v_hd + epsilon_robust (eq. 20)", "V",
              **NONNEGATIVE),
        _gain("k_s", "switching-function gain, eq. 18/46", "V s/m"),
        _gain("f_e", "known external-load term f_e, eq. 18/46", "V"),
        _gain("phi_hat_0", "initial estimate phi_hat(0) = [m*, b, k, v_dc], eq. 12",
              "V s^2/m, V s/m, V/m, V", length=4),
        _gain("switching", "'sat': boundary-layer law eq. 46; 'sign': eq. 18",
              choices=SWITCHING),
        _gain("v_min", "lower output limit (amplifier range)", "V"),
        _gain("v_max", "upper output limit (amplifier range)", "V"),
        _gain("anti_windup", "freeze adaptation while the output is saturated in "
              "the direction the update would deepen"),
        _gain("phi_hat_min", "lower projection bounds of phi_hat", length=4),
        _gain("phi_hat_max", "upper projection bounds of phi_hat", length=4),
        _gain("adaptation", "ablation switch: false freezes phi_hat (K^-1 = 0)"),
        _gain("max_adaptation_step", "the longest sample interval the adaptation (eq. 13) "
              "integrates over: after missed samples phi_hat moves by this step only, frozen "
              "over the rest of the gap (the rectangle rule would extrapolate the last sigma "
              "over all of it); a late tick (late_tick_rules) integrates at most one period "
              "anyway. At least 1/fs; 0: no limit", "s"),
        _gain("robust", "ablation switch: false removes the d term (d = 0)"),
        _gain("m_hat", "nominal mass of the stage (eq. 2, volt units): the (32)/(34) "
              "stability check and the late-tick course", "V s^2/m"),
        _gain("b_hat", "nominal damping of the stage: the stability check and the late-tick "
              "course", "V s/m"),
        _gain("k_hat", "nominal stiffness of the stage: the stability check, the late-tick "
              "course and the late-tick adaptation step", "V/m"),
        _gain("late_tick_rules", "a sample more than 1.5 periods after the last (a late tick: "
              "a starved host, lost positions): the error-driven terms scaled to one on-time "
              "tick's impulse, eq. 13 over at most one period, phi_hat_dc on the nominal "
              "stage's course (doc/realtime.md); false: every step as printed, however late"),
        _gain("velocity_estimator", "velocity estimator feeding e_p_dot",
              choices=VELOCITY_ESTIMATORS),
        _gain("velocity_cutoff_hz", "cut-off of 'filtered_difference'", "Hz"),
        _gain("alpha_beta", "(alpha, beta) gains of the 'alpha_beta' estimator",
              length=2, **NONNEGATIVE),
    ]


GAIN_NAMES = tuple(p.name for p in _gain_params())


def gains_from(values: Mapping[str, Any]) -> Gains:
    """Build ``Gains`` from a dict holding (at least) every gain parameter; its
    ``sample_period`` is ``1/fs`` where the dict has ``fs`` (the loop's rate, which decides
    what a late tick is)."""
    fs = values.get("fs")
    return Gains(**{name: values[name] for name in GAIN_NAMES},
                 sample_period=1.0 / fs if fs else 0.0)


CONTROLLER_TYPES = ("robust_adaptive", "pid")

# ~/state of the controller node: the controller's TERM_DOCS, then these (doc/nodes.md table)
STATE_EXTRA_DOCS = (
    ("x", "measured position used", "m"),
    ("x_d", "desired position used", "m"),
    ("x_d_dot", "desired velocity used", "m/s"),
    ("x_d_ddot", "desired acceleration used", "m/s^2"),
    ("enabled", "1 when the controller drives the output, 0 when disabled or in the safe "
                "state", "1"),
    ("safe_state", "1 while in the sensor-timeout safe state", "1"),
    ("tick_late", "real-time loop: how long after its deadline the tick of this sample woke "
                  "(more than 1/fs: a late tick); NaN over topics (no loop tick)", "s"),
)


def joints_param(what: str) -> Param:
    """``joints``: the joints of a node that can drive several (joint_trajectory_controller's
    parameter of that name); empty: the one joint ``joint_name``."""
    return Param("joints", (), f"the joints {what}, as joint_trajectory_controller's joints; "
                 "empty: the one joint joint_name. Several joints need the real-time loop "
                 "(stage_driver), one ControlCycle each in one tick", type="str[]",
                 read_only=True)


def _check_joint(values: Mapping[str, Any], joint: str, many: bool) -> Gains:
    # both parameter sets are validated whichever runs, so a later switch cannot fail
    def named(name: str) -> str:
        return f"{'gains' if name not in LIMIT_NAMES else 'limits'}.{joint}.{name}" \
            if many else name
    try:
        pid_gains_from(values)
        step, fs = values.get("max_adaptation_step"), values.get("fs")
        if step and fs and step * fs < 1.0 - 1e-9:
            # below one sample period the limit would change the law at every regular sample
            raise ParamError("max_adaptation_step", step, f"must be 0 (no limit) or >= 1/fs = "
                             f"{1.0 / fs:g} s")
        lo, hi = values["position_min"], values["position_max"]
        if not lo < hi:
            raise ParamError("position_min", lo, f"must be < position_max = {hi!r}")
        return gains_from(values)
    except ParamError as exc:
        if not many:
            raise
        raise ParamError(named(exc.name), exc.value, exc.rule, exc.index) from None


def _build_controller(values: Mapping[str, Any]) -> Gains:
    joints = CONTROLLER.joints(values)
    if len(joints) > 1 and not values["stage_driver"]:
        raise ParamError("joints", list(joints), "several joints need the real-time loop: "
                         "set stage_driver (over topics a controller drives one joint)")
    stall, fs = values.get("late_tick_error"), values.get("fs")
    if stall and fs and stall * fs < 1.0 - 1e-9:
        # the loop counts a stall among its late ticks (more than a period late)
        raise ParamError("late_tick_error", stall, f"must be >= 1/fs = {1.0 / fs:g} s")
    gains = [_check_joint(CONTROLLER.values_for(values, j), j, len(joints) > 1) for j in joints]
    return gains[0]


PID_GAIN_NAMES = tuple(p.name for p in pid_params()) + ("v_min", "v_max")
LIMIT_NAMES = ("position_min", "position_max")


def gain_names(values: Mapping[str, Any]) -> tuple:
    """The parameters that are gains of the controller ``controller_type`` selects."""
    return PID_GAIN_NAMES if values["controller_type"] == "pid" else GAIN_NAMES


def controller_gains_from(values: Mapping[str, Any]):
    """The gains of the controller ``controller_type`` selects: ``Gains`` or ``PidGains``."""
    if values["controller_type"] == "pid":
        return pid_gains_from(values)
    return gains_from(values)


def make_controller(values: Mapping[str, Any]):
    """The controller object a full set of controller-node values asks for (law or PID).

    Both share one interface (``update``, ``terms``, ``TERM_NAMES``, ``set_gains``,
    ``set_enabled``, ``reset``), so the node and the in-process loop run either.
    """
    if values["controller_type"] == "pid":
        return Pid(pid_gains_from(values))
    return RobustAdaptiveController(gains_from(values))


CONTROLLER = Schema(
    "robust_adaptive_controller",
    common_params() + [
        Param("controller_type", "robust_adaptive", "'robust_adaptive': the paper's law (eq. 46); "
              "'pid': the control_toolbox-style PID baseline (pid_* parameters; same topics, "
              "~/state with the PID's terms)", choices=CONTROLLER_TYPES, read_only=True),
    ] + _gain_params() + pid_params() + [
        joints_param("this controller drives"),
        Param("allow_partial_joints_goal", False, "a setpoint may name fewer than all joints "
              "(the others keep their reference), as joint_trajectory_controller's; false: such "
              "a setpoint is refused whole, with its reason", read_only=True),
        Param("position_min", 0.0, "travel limit, lower end: a setpoint point below it is "
              "refused whole (the stage stays where it was); a measured position below it for "
              "position_limit_timeout is a fault (safe state, ERROR). Default: the simulated "
              "stage's sensor range", "m"),
        Param("position_max", 45e-6, "travel limit, upper end (as position_min)", "m"),
        Param("position_limit_timeout", 0.01, "a measured position outside [position_min, "
              "position_max] for longer than this is a fault: the safe state (every joint of "
              "the loop) and ERROR on /diagnostics", "s", **POSITIVE, high=10.0),
        Param("safe_voltage", 0.0, "voltage published when disabled or in the safe state", "V",
              low=-20.0, high=120.0),
        Param("sensor_timeout", 0.004, "no position for this long: hold -- the last output "
              "stays, adaptation and integration are frozen, no jump; the first sample back "
              "is computed frozen, then the law continues bumplessly", "s", **POSITIVE, high=10.0),
        Param("safe_timeout", 0.5, "no position for this long (longer than sensor_timeout): "
              "safe state -- the output ramps from the held voltage to safe_voltage at "
              "safe_ramp_rate, ERROR on /diagnostics", "s", low=0.0, low_open=True, high=60.0),
        Param("safe_ramp_rate", 1000.0, "slew limit of the ramp to safe_voltage in the safe "
              "state", "V/s", low=0.0, low_open=True),
        Param("state_publish_rate", 50.0, "real time: rate of ~/state (as "
              "joint_trajectory_controller's, whose default is 50 Hz), every round(fs/rate)-th "
              "computed sample; >= fs: every sample (what bench.replay needs). Lockstep always "
              "publishes every sample", "Hz", low=0.0, low_open=True, read_only=True),
        Param("setpoint_timeout", 0.1, "no setpoint for this long holds the last position with "
              "zero velocity and acceleration", "s", **POSITIVE, high=60.0),
        Param("bumpless_start", True, "real time: the first output is safe_voltage (what a "
              "plant whose commands stopped ramps to) and the controller continues from it "
              "bumplessly, so a restarted controller takes over without a jump; false: the "
              "first output is the fresh controller's. Lockstep always starts fresh (it "
              "reproduces the in-process loop)", read_only=True),
        Param("clock_from_position", False, "use_sim_time only: the node clock follows the "
              "stamp of each accepted position sample instead of /clock. A lockstep plant "
              "publishes /clock = the stamp of the sample it sends, so the time is the same and "
              "the step has one message fewer; the sensor_timeout watchdog then sees time pass "
              "only while samples come (in lockstep the plant's lockstep_timeout reports a "
              "stalled loop). Off: rclpy's /clock time source", read_only=True),
    ] + realtime_params(loop=True) + loop_params(),
    _build_controller,
    "The paper's robust adaptive law (eq. 46) on each position sample.",
    maps=(JointMap("gains", tuple(dict.fromkeys(GAIN_NAMES + PID_GAIN_NAMES)),
                   "the gains of one joint (the law's, the PID's, the nominal stage, the "
                   "output limits), as joint_trajectory_controller's gains.<joint>.*"),
          JointMap("limits", LIMIT_NAMES, "the travel limits of one joint")),
)


MAX_CYCLE_S = 1e8     # 3 years: a cycle's points fit builtin_interfaces' int32 seconds


def _build_trajectory(values: Mapping[str, Any]) -> Trajectory:
    joints = list(values.get("joints") or ())
    if len(set(joints)) != len(joints) or not all(joints):
        raise ParamError("joints", joints, "must be distinct, non-empty names")
    batch, lead = values.get("points_per_message", 1), values.get("lead_samples", 0)
    if batch > lead + 1:   # a tick must still see its own point out (timebase.lead_stamps)
        raise ParamError("points_per_message", batch,
                         f"at most lead_samples + 1 = {lead + 1}")
    tr = Trajectory.from_waypoints(
        values["waypoints"], values["move_durations"], values["dwells"],
        velocities=values["velocities"], accelerations=values["accelerations"],
        cycles=values["cycles"], start_time=values["start_time"])
    # a cycle is sent as one message whose time_from_start values (builtin_interfaces/Duration,
    # int32 seconds) must fit, with start_time's bound of the same size
    if tr.period > MAX_CYCLE_S:
        raise ParamError("move_durations", list(values["move_durations"]),
                         f"a cycle (moves and dwells) must last at most {MAX_CYCLE_S:g} s, so "
                         f"that its points' times fit builtin_interfaces/Duration (it lasts "
                         f"{tr.period:g} s)")
    fs = values.get("fs")
    # a loop sampled at fs cannot see a shorter cycle, and in real time its knots would come
    # faster than they can be sent
    if fs and tr.cycles > 1 and tr.period * fs < 1.0:
        raise ParamError("cycles", tr.cycles, f"must be 1 for a cycle shorter than one sample "
                         f"(it lasts {tr.period:g} s, 1/fs = {1.0 / fs:g} s)")
    return tr


def _trajectory_params() -> list:
    """The parameters that define the trajectory (a change of one is a new trajectory)."""
    return [
        Param("waypoints", tuple(TRAJ["waypoints"]), "positions the quintic segments join",
              "m", min_length=2),
        Param("move_durations", tuple(TRAJ["move_durations"]), "duration of each move "
              "(one fewer than waypoints)", "s", **POSITIVE, min_length=1),
        Param("dwells", tuple(TRAJ["dwells"]), "hold at each waypoint before the move leaving "
              "it; the last one after the final move", "s", **NONNEGATIVE, min_length=2),
        Param("velocities", tuple(float(v) for v in TRAJ["velocities"]),
              "velocity at each waypoint", "m/s", min_length=2),
        Param("accelerations", tuple(float(a) for a in TRAJ["accelerations"]),
              "acceleration at each waypoint", "m/s^2", min_length=2),
        Param("cycles", int(TRAJ["cycles"]), "times the pattern is run (one cycle is built; "
              "10^9 cycles of the paper pattern are 19 years); a cycle repeated lasts at least one "
              "sample (1/fs)", low=1, high=1_000_000_000),
        Param("start_time", 0.0, "time (clock of the node) the trajectory starts at; at most "
              "1e8 s (3 years), so that its stamps fit builtin_interfaces/Time", "s",
              **NONNEGATIVE, high=1e8),
    ]


TRAJECTORY_NAMES = tuple(p.name for p in _trajectory_params())

TRAJECTORY = Schema(
    "trajectory_publisher",
    common_params() + _trajectory_params() + [
        Param("joints", (), "the joints the trajectory is sent for, each the same points, in "
              "one JointTrajectory (a controller of several joints); empty: the one joint "
              "joint_name", type="str[]", read_only=True),
        Param("autostart", True, "real time only: start the trajectory as soon as a reader "
              "of setpoint matches (true), or only at ~/restart (false: a run that a recorder, "
              "an operator or a test harness starts once everything is connected, so that the "
              "reference never jumps from a first start to a restart)", read_only=True),
        Param("lead_samples", 0, "use_sim_time only: on /clock t, publish the points up to "
              "t + lead_samples/fs as well, each stamped with its own time, so that a lockstep "
              "controller already holds the setpoint when the sample comes and a step is only "
              "the plant-controller round trip. Assumes /clock advances by 1/fs per tick; the "
              "point of any other tick (first, repeated, earlier, off the grid) is published "
              "at once and the lead restarts from it. The reader needs a setpoint backlog "
              "(the controller keeps one in sim time); 0: one point per tick, for the tick",
              low=0, high=1000, read_only=True),
        Param("points_per_message", 1, "use_sim_time only: the points sent ahead go out "
              "once this many are owed, together in one message (point i at header.stamp + "
              "time_from_start), so the controller takes one message per that many samples "
              "instead of one per sample; at most lead_samples + 1, and the points up to "
              "t + (lead_samples - points_per_message + 1)/fs are out after each tick. The "
              "points of a first, repeated or off-grid tick are always one message",
              low=1, high=1001, read_only=True),
    ],
    _build_trajectory,
    "Streams (x_d, x_d_dot, x_d_ddot) of the quintic trajectory, a point per sample (several "
    "to a message when sent ahead in lockstep).",
)
