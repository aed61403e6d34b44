"""The middleware's limit on this machine: a ping-pong between two rclpy processes (and between
two nodes of one process), and subscribers that take nothing (the floor of any recorder's cost).

``pingpong-drive`` publishes a ``sensor_msgs/JointState`` on ``ping`` (the loop's ``position``
type) and waits; ``pingpong-echo`` answers each with a ``std_msgs/Float64`` on ``pong`` (the
loop's ``voltage`` type); one message in flight, the QoS of the loop (reliable, KEEP_LAST 1).
The process entry points are subcommands of ``python -m bench.ros_loop``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from bench.procs import PY, cpu_seconds, ros_env, start, stop
from piezo_control.core.timebase import set_stamp
from piezo_control.interfaces import names


def _qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)


def make_executor(kind: str):
    """rclpy's SingleThreadedExecutor ("single") or the EventsExecutor ("events")."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor()


def pingpong_echo(executor: str = "single") -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.task import Future
    from std_msgs.msg import Float64
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node("bench_pong")
    pub = node.create_publisher(Float64, "pong", _qos())
    out = Float64()

    def on_ping(msg):
        out.data = msg.position[0] if msg.position else 0.0
        pub.publish(out)

    node.create_subscription(JointState, "ping", on_ping, _qos())
    ex = make_executor(executor)
    ex.add_node(node)
    never = Future()
    try:
        # spun in slices, as the nodes do (piezo_control.ros.process.spin): signals are handled in between
        while rclpy.ok():
            ex.spin_until_future_complete(never, timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


class _PingDriver:
    """The driving side of a ping-pong: one ``ping`` in flight, the next sent on each ``pong``;
    ``warmup`` round trips first, then ``n`` timed ones (``done`` completes)."""

    def __init__(self, pub, n: int, warmup: int):
        from rclpy.task import Future
        from sensor_msgs.msg import JointState
        self.pub, self.n, self.warmup = pub, n, warmup
        self.msg = JointState(name=["piezo"], position=[0.0])
        self.k, self.t0, self.t_end = 0, None, None
        self.done = Future()

    def send(self):
        set_stamp(self.msg.header.stamp, time.time_ns())
        self.msg.position[0] = float(self.k)
        self.pub.publish(self.msg)

    def on_pong(self, _msg):
        self.k += 1
        if self.k == self.warmup:
            self.t0, self.cpu0 = time.perf_counter(), time.process_time()
        if self.k >= self.n + self.warmup:
            if self.t_end is None:
                self.t_end, self.cpu1 = time.perf_counter(), time.process_time()
                self.done.set_result(True)
            return
        self.send()

    def result(self, **extra) -> dict:
        res = dict({"round_trips": self.n, "ok": self.t_end is not None}, **extra)
        if res["ok"]:
            dt = self.t_end - self.t0
            # CPU of the whole process (every thread, the middleware's too) per round trip
            res.update({"seconds": dt, "round_trips_per_s": self.n / dt,
                        "us_per_round_trip": 1e6 * dt / self.n,
                        "drive_cpu_us_per_round_trip": 1e6 * (self.cpu1 - self.cpu0) / self.n})
        return res


def pingpong_drive(n: int, out_path: str, executor: str = "single", warmup: int = 200,
                   timeout: float = 30.0) -> int:
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    rclpy.init()
    node = rclpy.create_node("bench_ping")
    driver = _PingDriver(node.create_publisher(JointState, "ping", _qos()), n, warmup)
    pong = node.create_subscription(Float64, "pong", driver.on_pong, _qos())
    ex = make_executor(executor)
    ex.add_node(node)
    # wait until the echo is matched both ways, then start
    t_start = time.monotonic()
    while driver.pub.get_subscription_count() < 1 or pong.get_publisher_count() < 1:
        time.sleep(0.02)
        if time.monotonic() - t_start > timeout:
            break
    driver.send()
    ex.spin_until_future_complete(driver.done, timeout_sec=timeout)
    res = driver.result(executor=executor)
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump(res, fh)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if res["ok"] else 1


def pingpong_inprocess(n: int, out_path: str, warmup: int = 200, timeout: float = 60.0) -> int:
    """The same ping-pong between two nodes of one process on one EventsExecutor (as
    ``piezo_sim.nodes.composed`` runs the loop): the reference for the composed lockstep graph."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    rclpy.init()
    ping, pong = rclpy.create_node("bench_ping"), rclpy.create_node("bench_pong")
    driver = _PingDriver(ping.create_publisher(JointState, "ping", _qos()), n, warmup)
    pub_pong = pong.create_publisher(Float64, "pong", _qos())
    out = Float64()

    def on_ping(m):
        out.data = m.position[0]
        pub_pong.publish(out)

    pong.create_subscription(JointState, "ping", on_ping, _qos())
    ping.create_subscription(Float64, "pong", driver.on_pong, _qos())
    ex = EventsExecutor()
    ex.add_node(ping)
    ex.add_node(pong)
    t_start = time.monotonic()
    while (driver.pub.get_subscription_count() < 1 or pub_pong.get_subscription_count() < 1) \
            and time.monotonic() - t_start < timeout:
        ex.spin_once(timeout_sec=0.05)
    driver.send()
    ex.spin_until_future_complete(driver.done, timeout_sec=timeout)
    res = driver.result(executor="events", in_process=True)
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump(res, fh)
    sys.stdout.flush()
    os._exit(0 if res["ok"] else 1)   # the EventsExecutor's teardown (see piezo_control.ros.process)


def _run(cmd: list, env: dict, log: str, timeout: float) -> tuple:
    """Run ``cmd`` to its end (:func:`bench.procs.start`): ``(exit code, its output's tail)``."""
    p = start(cmd, env, log)
    try:
        code = p.wait(timeout)
    except subprocess.TimeoutExpired:
        code = stop({"p": p})["p"]
    with open(log, encoding="utf-8", errors="replace") as fh:
        return code, fh.read()[-400:]


def pingpong_one_process(n: int, tmp: str, domain: int) -> dict:
    """:func:`pingpong_inprocess` in a process of its own; its result."""
    out = os.path.join(tmp, "pingpong_inprocess.json")
    if os.path.exists(out):
        os.remove(out)
    code, tail = _run([PY, "-m", "bench.ros_loop", "pingpong-inprocess", "--n", str(n),
                       "--out", out], ros_env(domain), out + ".log", 180)
    if code != 0 or not os.path.exists(out):
        return {"ok": False, "reason": f"in-process ping-pong failed (rc {code}): {tail}"}
    with open(out, encoding="utf-8") as fh:
        return dict(json.load(fh), domain=domain)


def _settled_cpu(pid: int, timeout: float = 60.0) -> float | None:
    """The CPU seconds of process ``pid`` once it idles (less than 5 ms in 0.2 s)."""
    last, end = cpu_seconds(pid), time.monotonic() + timeout
    while last is not None and time.monotonic() < end:
        time.sleep(0.2)
        now = cpu_seconds(pid)
        if now is None or now - last < 0.005:
            return now
        last = now
    return last


def pingpong(n: int, tmp: str, domain: int, executor: str = "single") -> dict:
    """Round trips per second between two processes (see the module docstring)."""
    env = ros_env(domain)
    out = os.path.join(tmp, f"pingpong_{executor}.json")
    if os.path.exists(out):
        os.remove(out)
    echo = start([PY, "-m", "bench.ros_loop", "pingpong-echo", "--executor", executor], env,
                 os.path.join(tmp, f"pingpong_{executor}_echo.log"))
    t0 = time.perf_counter()
    c0 = _settled_cpu(echo.pid)    # after its start-up: from here it only answers pings
    try:
        code, tail = _run([PY, "-m", "bench.ros_loop", "pingpong-drive", "--n", str(n),
                           "--out", out, "--executor", executor], env, out + ".log", 120)
        c1 = cpu_seconds(echo.pid)
    finally:
        codes = stop({"echo": echo})
    wall = time.perf_counter() - t0
    if code != 0 or not os.path.exists(out):
        return {"ok": False, "executor": executor, "reason": f"ping-pong failed (rc "
                f"{code}): {tail}"}
    with open(out, encoding="utf-8") as fh:
        res = json.load(fh)
    res["echo_exit_code"] = codes["echo"]
    res["domain"] = domain
    if c0 is not None and c1 is not None:
        res["echo_cpu_share"] = (c1 - c0) / wall
        # the echo idles before and after (its threads wake rarely): its CPU is that of the
        # warm-up and the timed round trips, one take and one publish each
        res["echo_cpu_us_per_round_trip"] = 1e6 * (c1 - c0) / (n + 200)
    return res


def null_subscribers(topics: str, matched: str = "") -> int:
    """Subscriptions to ``topics`` (the recorder's defaults and ``/clock``) that are matched and
    never taken: no executor, KEEP_LAST 1, raw. What the loop pays for delivering its messages
    to one more process, whatever that process then does with them (the floor of any
    recorder's cost). ``matched``: a file written once every subscription has a writer (or
    after 60 s), which the monitor's gate waits for: the loop steps with them in place."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    rclpy.init()
    node = rclpy.create_node("bench_null_subscribers")
    qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    types = null_types()
    subs = [node.create_subscription(types[t], t, lambda _m: None, qos, raw=True)
            for t in topics.split(",")]
    t_end = time.monotonic() + 60.0
    try:
        while matched and time.monotonic() < t_end and min(
                s.get_publisher_count() for s in subs) < 1:
            time.sleep(0.02)
        if matched:
            with open(matched, "w", encoding="utf-8") as fh:
                fh.write("matched\n")
        while rclpy.ok():
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        del subs
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def null_types() -> dict:
    """Topic -> message class: the recorder's default topics (at the root) and ``/clock``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from trajectory_msgs.msg import JointTrajectory
    from piezo_control.nodes.recorder import DEFAULT_TOPICS
    by_last = {names.POSITION: JointState, names.SETPOINT: JointTrajectory,
               names.VOLTAGE: Float64, names.STATE: JointState, names.GROUND_TRUTH: JointState,
               names.DIAGNOSTICS.lstrip("/"): DiagnosticArray}
    out = {"/" + t.lstrip("/"): by_last[t.rsplit("/", 1)[-1]] for t in DEFAULT_TOPICS}
    out[names.CLOCK] = Clock
    return out


def pingpong_beside(tmp: str, domain: int, n: int = 5000) -> float | None:
    """EventsExecutor ping-pong round trips/s, measured next to a lockstep run (the
    middleware's limit at that moment: the load of this machine changes within minutes)."""
    pp = pingpong(n, tmp, domain, executor="events")
    return pp["round_trips_per_s"] if pp.get("ok") else None
