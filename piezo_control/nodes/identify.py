"""``identify``: excites a stage open loop, records the response, writes controller parameters.

    ros2 run piezo_control identify --ros-args -p output:=runs/id/bag -p params_file:=my.yaml
    ros2 run piezo_control identify --ros-args -p stage_driver:=sim --params-file config/paper.yaml
    identify --bag runs/id/bag [--params-file my.yaml]      # an existing bag, no ROS
    identify --help                                         # both forms and the parameters

The node owns the parameters (:data:`piezo_control.identification.schema.IDENTIFY`; building
them checks the excitation against the safe range, so a refused excitation ends the process
with one line and exit code 2 before anything is published or written), the topics and the
exit. It runs the excitation one of two ways, as the controller closes its loop
(``stage_driver``, the controller's parameter):

* **over the topics** (``stage_driver`` empty): it answers each ``position`` sample
  (sensor_msgs/JointState) with the next command of the excitation on the relative ``voltage``
  topic (std_msgs/Float64), as a controller would, so it drives the simulated plant in lockstep
  or in real time and a user's driver alike (in real time ``thread_priority`` and
  ``cpu_affinity`` apply to the process, as the controller's do); the simulated plant's lockstep
  start also waits for both ends of ``setpoint``, which the node therefore holds (it never
  publishes a setpoint).
* **in the real-time loop** (``stage_driver`` set: the stage driver a lab controls its stage
  with, ``piezo_control.realtime.driver``): the loop's thread reads the driver and writes the
  next command for each new sample (:class:`~piezo_control.identification.playback.Playback`
  in the :class:`~piezo_control.realtime.loop.RealtimeLoop`, with the thread's scheduling
  parameters of the controller); the driver's parameters are on its own parameter node
  (:class:`piezo_control.nodes.loop_shell.DriverNode`: ``piezo_plant`` for ``sim``, so the
  same params file sets the stage), and a timer copies every sample out of the loop's ring,
  into the bag once the loop has stopped
  (:class:`~piezo_control.identification.record.LoopRecord`). A late tick is recorded
  as it happened: each command logged at the instant it was written, a grid sample the loop
  did not read as a gap (see ``doc/identification.md``). A driver error, no sample
  for ``sample_timeout`` or a stop signal end the excitation with a ramp to ``v_rest`` at
  ``safe_ramp_rate``; the loop leaves the stage there.
* **several joints** (``joints``, the controller's parameter; only through a stage driver of
  that many channels): every joint identified one after another in one run of the loop
  (:class:`~piezo_control.identification.playback.JointPlaybacks`: each joint's excitation in
  turn, every other joint held at ``v_rest``), a bag per joint (``<output>/<joint>``, each the
  one-joint bag), each joint's fit and tuning as one joint's, one params file of them all
  (:func:`piezo_control.identification.pipeline.identify_joints`).

Positions and commands go to a bag (:class:`piezo_control.recording.bag.BagSink`,
:mod:`piezo_control.identification.record`). After the last command's sample the bag is closed
and the fit, tuning and files are :func:`piezo_control.identification.pipeline.identify` (no
parameters from a failed fit, an interrupted run or a failed stage: one line, exit 2).
``--bag`` skips the node and runs that pipeline on a recorded bag. The process uses one BLAS
thread unless ``OPENBLAS_NUM_THREADS`` says otherwise: the fit's matrices are small, and
further threads only spin beside the work.
"""

from __future__ import annotations

import datetime
import math
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy loads

import numpy as np  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from piezo_control.core.timebase import period_ns  # noqa: E402
from piezo_control.drivers.daqmx import DAQMX  # noqa: E402
from piezo_control.identification.playback import (JointPlaybacks, Playback,  # noqa: E402
                                                   WriteInstants)
from piezo_control.identification.record import (POSITION_TYPE, VOLTAGE_TYPE,  # noqa: E402
                                                 LoopRecord, RingRows, cdr_position,
                                                 cdr_voltage)
from piezo_control.identification.schema import IDENTIFY, NODE_NAME  # noqa: E402
from piezo_control.interfaces import names  # noqa: E402
from piezo_control.interfaces.messages import BadInput, parse_position  # noqa: E402
from piezo_control.realtime import driver as drivers  # noqa: E402
from piezo_control.realtime.clock import MonotonicClock  # noqa: E402
from piezo_control.realtime.handover import SampleRing, sample_fields  # noqa: E402
from piezo_control.realtime.loop import RealtimeLoop  # noqa: E402
from piezo_control.recording.bag import BagSink, RecorderError, to_bag_qos  # noqa: E402
from piezo_control.ros.clock import steady_clock  # noqa: E402
from piezo_control.ros.diagnostics import guarded, log_at  # noqa: E402
from piezo_control.ros.parameters import SchemaParameters, StartupError, help_text  # noqa: E402
from piezo_control.ros.process import main as run_main, print_help, wants_help  # noqa: E402
from piezo_control.ros.qos import loop_qos  # noqa: E402
from piezo_control.ros.realtime import apply_realtime  # noqa: E402

TAKE_PERIOD_S = 0.2        # the ring's rows copied out this often (it holds the whole run)
RING_SECONDS = 2.0         # ring rows beyond the excitation's samples: ticks without a sample


def _say(text: str) -> None:
    print(f"{NODE_NAME}: {text}", file=sys.stderr, flush=True)


def open_driver(node, name: str, clock) -> tuple:
    """The stage driver ``name`` on ``clock``, its parameters on a parameter node of its own
    beside ``node`` (:class:`~piezo_control.nodes.loop_shell.DriverNode`, as the controller
    holds them): ``(driver, [that node], its values)``; :class:`StartupError` in one line."""
    from piezo_control.nodes.loop_shell import open_driver_parameters
    factory, companions, values = open_driver_parameters(node, name)
    try:
        driver = factory(values, clock)
    except Exception as exc:   # a driver that cannot be built: one line, exit 2
        for n in companions:
            n.destroy_node()
        raise StartupError(f"stage driver {name!r}: {exc}") from None
    return driver, companions, values


class DriverRun:
    """The excitation in the real-time loop with a stage driver, a member of the node (see the
    module docstring); ``start(record)`` starts the loop's thread."""

    def __init__(self, node, values: dict, config):
        self.node = node
        name = values["stage_driver"]
        self.clock = MonotonicClock(int(values["spin_before_deadline"] * 1e9))
        self.driver, self.companions, dvalues = open_driver(node, name, self.clock)
        try:
            drivers.check_limits(self.driver, config.limits.v_min, config.limits.v_max)
            if "fs" in dvalues and dvalues["fs"] != config.fs:
                raise drivers.DriverError(
                    f"fs = {config.fs:g} Hz here, {dvalues['fs']:g} Hz on the stage driver: "
                    "one command answers each sample, so they must be the same")
        except drivers.DriverError as exc:
            for n in self.companions:
                n.destroy_node()
            raise StartupError(f"stage driver {name!r}: {exc}") from None
        self.period_ns = period_ns(config.fs)
        self.joints = config.joints
        many = len(self.joints) > 1
        timing = {"safe_voltage": config.design.v_rest,
                  "safe_ramp_rate": values["safe_ramp_rate"],
                  "sample_timeout": config.sample_timeout,
                  "start_timeout": config.start_timeout}
        self.playback = (JointPlaybacks(self.joints, config.excitation, self.clock, **timing)
                         if many else Playback(config.excitation, self.clock, **timing))
        n = self.playback.n
        # ROS time = the loop's clock + a fixed offset, as the controller's loop has it
        self.epoch_ns = node.get_clock().now().nanoseconds - self.clock.now_ns()
        self.ring = SampleRing(n + math.ceil(RING_SECONDS * config.fs),
                               width=len(sample_fields(self.joints if many else None)))
        try:       # (a driver whose channels are not the joints: one line)
            self.loop = RealtimeLoop(
                WriteInstants(self.driver, self.playback, self.clock), self.playback,
                self.period_ns, self.clock, epoch_ns=self.epoch_ns,
                state_every=n + 1, ring=self.ring,
                sched={"priority": values["thread_priority"], "cpus": values["cpu_affinity"],
                       "lock_memory": values["lock_memory"]})
        except drivers.DriverError as exc:
            for c in self.companions:
                c.destroy_node()
            raise StartupError(f"stage driver {name!r}: {exc}") from None
        self.records = []
        self._closed = False

    @property
    def record(self):
        """The first joint's record (the one joint's), None before the start."""
        return self.records[0] if self.records else None

    def make_records(self, sinks) -> list:
        """A :class:`LoopRecord` per joint into ``sinks`` (``[(sink, c_pos, c_volt)]`` in
        ``joints`` order), sharing the rows they take."""
        if len(self.joints) == 1:
            return [LoopRecord(*sinks[0], self.joints[0], self.playback, self.ring,
                               self.epoch_ns)]
        rows = RingRows(self.ring)
        return [LoopRecord(*sink, j, c, self.ring, self.epoch_ns, joints=self.joints,
                           samples=seg, rows=rows)
                for sink, j, c, seg in zip(sinks, self.joints, self.playback.cycles,
                                           self.playback.segments)]

    def start(self, records: list) -> None:
        self.records = records
        self.node.create_timer(TAKE_PERIOD_S, guarded(self.node, self.take))
        self.loop.start()

    def take(self) -> None:
        """The ROS side's timer: the loop's log lines, its rows copied out, the end."""
        self._write_logs()
        self.records[0].take()          # (the records share the rows)
        node, pb, loop = self.node, self.playback, self.loop
        if pb.failed is not None:
            node.error = pb.failed + (f" ({loop.error})" if loop.error else "")
            node.done = True
        elif pb.done:
            node.done = True
        elif loop.finished.is_set():     # the driver did not start, or the loop ended
            node.error = loop.error or "the real-time loop ended before the excitation"
            node.done = True

    def _write_logs(self) -> None:
        log = self.node.get_logger()
        while len(self.loop.logs):
            log_at(log, *self.loop.logs.take())

    def close(self) -> str:
        """Stop the loop (it ramps to v_rest and writes it), then the samples into the bag;
        the run's figures in one line. Idempotent."""
        if self._closed:
            return ""
        self._closed = True
        ok = self.loop.stop(timeout=2.0)
        self._write_logs()
        for rec in self.records:
            rec.finish()
        loop = self.loop
        stamps = [s for rec in self.records for s in rec.stamps]
        delays = (np.concatenate([rec.write_delays_us() for rec in self.records])
                  if stamps else np.zeros(1))
        read = len(stamps)
        grid = (stamps[-1] - stamps[0]) // self.period_ns + 1 if read else 0
        left = ", ".join(f"{v:g}" for v in loop.vs)
        return (("" if ok else "the real-time loop did not stop within 2 s; ")
                + f"loop: {loop.ticks} ticks, {loop.late_ticks} late by more than a period, "
                f"{loop.skipped} deadlines skipped, {grid - read} grid samples not read; "
                f"command written after its sample by {np.median(delays):.0f} us (median), "
                f"{np.percentile(delays, 99):.0f} us (p99), {delays.max():.0f} us (max); "
                f"stage left at {left} V")


class IdentifyNode(Node):
    """Runs the excitation, over the topics or in the real-time loop, and records it."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = SchemaParameters(self, IDENTIFY)   # StartupError: refused before start
        values = self.params.values
        self.config = IDENTIFY.build(values)
        self.v = [float(u) for u in self.config.excitation]
        self.done = False
        self.error = None
        self.rt = None
        self.companions = []
        durable = bool(self.get_parameter("use_sim_time").value)
        if values["stage_driver"]:
            if durable:
                raise StartupError("stage_driver runs the excitation in real time: use_sim_time "
                                   "must be false (lockstep runs over the topics)")
            self.rt = DriverRun(self, values, self.config)   # before the bag: refused first
            self.companions = self.rt.companions
        out = self.config.output or datetime.datetime.now().strftime(
            "identify_%Y_%m_%d-%H_%M_%S")
        joints = self.config.joints
        qos_in = loop_qos("reliable", 10000)
        qos_out = loop_qos("reliable", 1, durable=durable)
        self.sinks = []
        try:
            if len(joints) > 1:        # a bag per joint, each one joint's, in one folder
                if os.path.lexists(out):
                    raise RecorderError(f"output {out!r} exists already: refusing to overwrite "
                                        "it (choose another output or remove it)")
                os.makedirs(out)
            for j in joints:
                self.sinks.append(self._bag(os.path.join(out, j) if len(joints) > 1 else out,
                                            qos_in, qos_out))
        except (RecorderError, OSError) as exc:
            for sink in self.sinks:
                sink[0].close()
            for n in self.companions:
                n.destroy_node()
            raise StartupError(str(exc)) from None
        self.sink, self.c_pos, self.c_volt = self.sinks[0]
        self.out = out
        if self.rt is not None:
            self.rt.start(self.rt.make_records(self.sinks))
            how = (f"in the real-time loop, stage driver '{values['stage_driver']}'"
                   + (f", joints {', '.join(joints)} one after another" if len(joints) > 1
                      else ""))
        else:
            self._make_topic_path(qos_in, qos_out)
            how = "over the topics"
            if not durable:     # real time over the topics: the process's, as the controller's
                apply_realtime(self.get_logger(), values["thread_priority"],
                               values["cpu_affinity"])
        self.get_logger().info(f"exciting {len(self.v)} samples "
                               f"({self.config.design.v_lo:g}..{self.config.design.v_hi:g} V)"
                               f"{' per joint' if len(joints) > 1 else ''} {how} into "
                               f"{out if len(joints) > 1 else self.sink.path}")

    def _bag(self, path: str, qos_in, qos_out) -> tuple:
        """``(sink, position connection, voltage connection)`` of a new bag at ``path``."""
        sink = BagSink(path, recorder="piezo_control.nodes.identify")
        return (sink,
                sink.add_topic(self.resolve_topic_name(names.POSITION), POSITION_TYPE,
                               [to_bag_qos(qos_in)]),
                sink.add_topic(self.resolve_topic_name(names.VOLTAGE), VOLTAGE_TYPE,
                               [to_bag_qos(qos_out)]))

    # -- over the topics ----------------------------------------------------------------------
    def _make_topic_path(self, qos_in, qos_out) -> None:
        self.pub = self.create_publisher(Float64, names.VOLTAGE, qos_out)
        # the simulated plant's lockstep start waits for both ends of setpoint
        self.create_publisher(JointTrajectory, names.SETPOINT, loop_qos("reliable", 1))
        self.create_subscription(JointTrajectory, names.SETPOINT, lambda _m: None,
                                 loop_qos("reliable", 1))
        self.create_subscription(JointState, names.POSITION,
                                 guarded(self, self._on_position), qos_in)
        self.t, self.x, self.sent = [], [], []
        self._stamps = set()
        self.rejected = None           # why the last ignored position message was ignored
        self._last_wall = None
        self._wall0 = steady_clock().now()
        self._watch = self.create_timer(0.1, guarded(self, self._on_watch), clock=steady_clock())

    def _on_position(self, msg: JointState) -> None:
        if self.done:
            return
        try:
            k, x = parse_position(msg, self.config.joint_name)
        except BadInput as exc:
            self.rejected = str(exc)
            return
        if k in self._stamps:        # a repeated sample (lockstep resend): answered again
            i = self.t.index(k)
            self.pub.publish(Float64(data=self.sent[i]))
            return
        i = len(self.t)
        self.t.append(k)
        self.x.append(x)
        self._stamps.add(k)
        self._last_wall = steady_clock().now()
        v = self.v[i] if i < len(self.v) else self.v[-1]
        self.sent.append(v)
        self.pub.publish(Float64(data=v))
        st = self.sink.typestore
        self.sink.write([(self.c_pos, k, cdr_position(st, k, self.config.joint_name, x,
                                                      msg.header.frame_id)),
                         (self.c_volt, k, cdr_voltage(st, v))])
        if i + 1 >= len(self.v):
            self.done = True

    def _on_watch(self) -> None:
        now = steady_clock().now()
        if self._last_wall is None:
            if (now - self._wall0).nanoseconds * 1e-9 > self.config.start_timeout:
                self.error = (f"no '{names.POSITION}' sample within {self.config.start_timeout:g}"
                              " s: is the stage running?"
                              + (f" (position messages ignored: {self.rejected})"
                                 if self.rejected else ""))
                self.done = True
        elif (now - self._last_wall).nanoseconds * 1e-9 > self.config.sample_timeout:
            self.error = (f"the stage stopped sending '{names.POSITION}' after {len(self.t)} of "
                          f"{len(self.v)} samples")
            self.done = True

    # -- the end ------------------------------------------------------------------------------
    def samples(self) -> int:
        if self.rt is not None:
            return sum(len(r.stamps) for r in self.rt.records)
        return len(self.t)

    def response(self) -> tuple:
        """``(t, v, x, commands)`` as the fit takes it (the same as ``load_response`` of the
        bag; over the topics each command at its sample: ``commands`` None)."""
        if self.rt is not None:
            return self.rt.record.response(self.rt.period_ns)
        return [(k - self.t[0]) * 1e-9 for k in self.t], self.sent, self.x, None

    def responses(self) -> dict:
        """Several joints: ``{joint: (t, v, x, commands)}``, each joint's own excitation."""
        return {j: r.response(self.rt.period_ns)
                for j, r in zip(self.config.joints, self.rt.records)}

    def exit_report(self) -> str:
        """On the way out (a signal, the end of the run, or a bug): the loop stopped at the
        safe voltage, the bag closed, whatever it holds."""
        loop = self.rt.close() if self.rt is not None else ""
        for sink, _, _ in self.sinks:
            sink.close()
        many = len(self.sinks) > 1
        total = len(self.v) * len(self.sinks)
        return (f"bag{'s' if many else ''} closed: {self.samples()} of {total} samples in "
                f"{self.out + ' (a bag per joint)' if many else self.sink.path}"
                + (f"; {loop}" if loop else ""))

    def destroy_node(self):
        if self.rt is not None:       # the loop first: it ramps the stage to v_rest
            self.rt.close()
        return super().destroy_node()


def build(**kwargs) -> list:
    """The node and the stage driver's parameter node (none over the topics)."""
    node = IdentifyNode(**kwargs)
    return [node] + node.companions


def finished(node: IdentifyNode) -> bool:
    return node.done


def fit_and_write(node: IdentifyNode) -> int:
    """After the run (ROS shut down): fit, tune and write; the exit code (0, or 2 with one
    line: a stage that stopped answering, a signal before the last sample, a failed fit)."""
    if node.error or not node.done:
        _say((node.error or "interrupted") + "; no parameters written")
        return 2
    # the fit's scipy is imported only now: a second of every start otherwise
    from piezo_control.identification.fit import IdentificationError
    from piezo_control.identification.pipeline import identify
    c = node.config
    try:
        if len(c.joints) > 1:
            from piezo_control.identification.pipeline import identify_joints
            identify_joints(node.responses(), tau=c.tau, params_file=c.params_file,
                            stage_driver=c.stage_driver, figures=c.figures, source=c.source,
                            n_random=c.n_random, n_starts=c.n_starts, log=_say,
                            timing_model=c.timing_model)
            return 0
        t, v, x, commands = node.response()
        identify(t, v, x, tau=c.tau, params_file=c.params_file,
                 figures=c.figures, source=c.source, n_random=c.n_random,
                 n_starts=c.n_starts, log=_say, commands=commands,
                 timing_model=c.timing_model)
    except IdentificationError as exc:
        _say(str(exc))
        return 2
    return 0


def usage() -> str:
    """``--help``: the ros-args form, the offline ``--bag`` form and the node's parameters."""
    node, rest = help_text(NODE_NAME, [IDENTIFY, DAQMX]).split("\n", 1)
    from piezo_control.identification.pipeline import parser
    offline = parser().format_usage().strip().removeprefix("usage: ")
    return (f"{node}\n   or: {offline}\n       (a recorded bag, no ROS: "
            f"{NODE_NAME} --bag BAG --help for its options)\n{rest}")


def main(args=None) -> int:
    argv = sys.argv[1:] if args is None else list(args)
    if "--bag" in argv:
        from piezo_control.identification.pipeline import cli
        return cli(argv)
    if wants_help([NODE_NAME, *argv]):
        return print_help(usage())
    return run_main(build, NODE_NAME, None if args is None else [NODE_NAME, *argv],
                    until=finished, after=fit_and_write)


if __name__ == "__main__":
    sys.exit(main())
