"""Record topics of the loop into a rosbag2 bag (format version 9, MCAP storage), for analysis.

    ros2 run piezo_control recorder --ros-args -p output:=runs/paper/bag [-p use_sim_time:=true]
    python -m piezo_control.nodes.recorder --ros-args -p output:=runs/paper/bag

``ros2 bag`` is not installable here, so this node writes the bag itself with the ``rosbags``
library; the result is an ordinary Jazzy bag that ``ros2 bag info/play``, PlotJuggler and
Foxglove open, and that ``analyze`` turns into the paper's figures.

* Topics: the ``topics`` parameter (relative names resolve in the recorder's namespace, so
  ``-r __ns:=/x`` records axis x). A topic is subscribed as soon as it appears on the graph with
  a publisher (the graph is polled every ``discovery_period``), its type read from the graph.
* Bytes unchanged: subscriptions are ``raw=True``; the CDR the publisher sent goes to disk,
  never deserialised and re-serialised. The message definitions and RIHS01 type hashes in the
  bag come from rosbags' Jazzy typestore.
* QoS like ``ros2 bag record``: reliable only when every publisher is reliable, else best effort
  (a reliable subscription would not match a best-effort publisher); transient local only when
  every publisher is; a deep KEEP_LAST history (``qos_depth``) so a burst loses nothing. The
  publishers' offered profiles are recorded in the bag (``offered_qos_profiles``).
* ``~/ready`` (std_msgs/Bool, latched): true once every topic is subscribed and matched to all
  its publishers. The recorder is not part of the lockstep loop, so a plant that must not start
  before the recorder listens has to wait for it; ``/diagnostics`` reports the counts.
* No callback per message: the subscriptions live on a helper node ``<name>_inbox`` that no
  executor spins; a recording thread takes everything queued every ``poll_period`` (5 ms) and
  writes it. Nothing the loop does waits for this process or its disk.
* Timestamps: the node clock at reception. The middleware's reception time orders each batch;
  with ``use_sim_time`` the stamp is the simulated time of the last ``/clock`` received before
  the message (the recorder follows ``/clock`` on its own subscription), else the reception
  time itself. Never decreasing.
* Lost messages are counted, not assumed away: on a topic with one publisher a gap in its
  publication sequence numbers is a lost message (``/diagnostics``, the closing line).
* CPU: about 20-40 us per message here (middleware included), against about 50-60 us for an
  executor callback per message. With ``use_sim_time`` rclpy's own time source (a second
  ``/clock`` subscription with a Python callback per message, a third of the recorder's CPU in
  lockstep) is detached; the inbox sets the node's clock from the ``/clock`` it follows. On a
  machine with few cores it still competes with the loop, so the recording thread runs at a
  lower priority (``nice``, +10) and relies on its deep queues; the middleware's receive threads
  keep their priority (a message the transport drops is lost for good when the writer keeps
  only its last sample, as in real time) unless ``nice_middleware`` (``piezo_sim.graph.runner`` sets it
  in lockstep, where the writers keep 10000 samples). The cost to the loop is measured by
  ``python -m bench`` (BENCHMARKS.md, "The cost of recording").
* SIGINT/SIGTERM: stop, take what is still arriving (the backlog of a recorder that lags, until
  nothing came for 0.1 s or ``drain_timeout``), write it, close the bag (MCAP summary +
  ``metadata.yaml``) and exit 0. (Messages already received stay takeable after their
  publisher's process has ended: stopping the loop first is fine.)
* Refuses to overwrite: an existing ``output`` is an error (one line, exit code 2). Parent
  folders are created.
"""

from __future__ import annotations

import datetime
import importlib
import os
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Mapping

from piezo_control.core.params import Param, ParamError, Schema
from piezo_control.core.timebase import stamp_to_ns
from piezo_control.ros.compat import take_serialized

DEFAULT_TOPICS = ("position", "setpoint", "voltage", "robust_adaptive_controller/state",
                  "piezo_plant/ground_truth", "/diagnostics")


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's validated settings (built by :data:`RECORDER`)."""

    topics: tuple
    output: str
    discovery_period: float
    qos_depth: int
    poll_period: float
    drain_timeout: float
    nice: int
    nice_middleware: bool


def _build(values: Mapping[str, Any]) -> RecorderConfig:
    topics = tuple(values["topics"])
    for name in topics:
        if not name or name != name.strip():
            raise ParamError("topics", list(topics), f"topic {name!r} must be a non-empty name")
    if len(set(topics)) != len(topics):
        raise ParamError("topics", list(topics), "must not repeat a topic")
    return RecorderConfig(topics, values["output"], values["discovery_period"],
                          values["qos_depth"], values["poll_period"], values["drain_timeout"],
                          values["nice"], values["nice_middleware"])


RECORDER = Schema("recorder", [
    Param("topics", DEFAULT_TOPICS,
          "topics to record; relative names resolve in the recorder's namespace",
          min_length=1, read_only=True),
    Param("output", "",
          "bag folder to create (must not exist; parents are created); empty: "
          "rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory", read_only=True),
    Param("discovery_period", 0.1, "how often the graph is polled for topics not yet recorded",
          unit="s", low=0.001, high=60.0, read_only=True),
    Param("qos_depth", 10000, "subscription history depth (KEEP_LAST): the backlog a lagging "
          "recorder absorbs without losing a message (4 s of a 2.5 kHz topic)", low=1,
          high=1_000_000, read_only=True),
    Param("nice", 10, "add this to the nice value of the recorder's Python threads (executor, "
          "bag writer; not the middleware's receive threads) so that on a busy machine the loop "
          "gets the CPU first; the deep queues (qos_depth) absorb the delay and the recorder "
          "catches up while the loop waits (0: leave it)", low=0, high=19, read_only=True),
    Param("nice_middleware", False, "lower the middleware's threads (its receive threads) by "
          "'nice' too: the loop gets the CPU first even for receiving; safe only where the "
          "writers keep a deep history (lockstep: 10000 samples), since a receive thread that "
          "falls behind a KEEP_LAST 1 writer (real time) loses samples", read_only=True),
    Param("poll_period", 0.005, "the recording thread takes the queued messages of every topic "
          "and writes them this often", unit="s", low=0.0005, high=1.0, read_only=True),
    Param("drain_timeout", 5.0, "on SIGINT/SIGTERM, the longest the recorder keeps taking the "
          "messages still on their way (its backlog) before it closes the bag; it stops as soon "
          "as nothing came for 0.1 s", unit="s", low=0.0, high=600.0, read_only=True),
], _build, description="records topics into a rosbag2 (MCAP) bag")


class RecorderError(RuntimeError):
    """A condition that stops the recorder with exit code 2 (the message is the one line)."""


def default_output(now: datetime.datetime | None = None) -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS``, the folder name ``ros2 bag record`` would choose."""
    now = now or datetime.datetime.now()
    return now.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


# --- QoS -------------------------------------------------------------------------------------

def adapt_qos(offered, depth: int):
    """The subscription profile ``ros2 bag record`` would pick for these publisher profiles.

    Reliable only if every publisher is reliable (a reliable reader does not match a best-effort
    writer); transient local only if every publisher is (so late-joining works where it can,
    and never an incompatible request); KEEP_LAST ``depth``.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    offered = list(offered)
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _qos_time(duration):
    from rosbags.interfaces import QosTime

    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def to_bag_qos(profile):
    """An rclpy ``QoSProfile`` as the rosbags ``Qos`` written to ``offered_qos_profiles``."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability)

    def enum(kind, policy):
        return kind[policy.name] if policy.name in kind.__members__ else kind.UNKNOWN

    return Qos(history=enum(QosHistory, profile.history), depth=int(profile.depth),
               reliability=enum(QosReliability, profile.reliability),
               durability=enum(QosDurability, profile.durability),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=enum(QosLiveliness, profile.liveliness),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def _describe(qos) -> str:
    return f"{qos.reliability.name.lower()}, {qos.durability.name.lower()}, depth {qos.depth}"


# --- the bag ----------------------------------------------------------------------------------

class BagSink:
    """A rosbag2 v9 MCAP writer that a recording thread and the node's thread may share."""

    def __init__(self, path: str):
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
        from rosbags.typesys import Stores, get_typestore

        self.path = os.path.abspath(path)
        if os.path.lexists(self.path):
            raise RecorderError(f"output {path!r} exists already: refusing to overwrite it "
                                "(choose another output or remove it)")
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        try:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise RecorderError(f"cannot create the bag {path!r}: {exc}") from None
        self._writer.set_custom_data("recorder", "piezo_control.nodes.recorder")
        self.counts: dict = {}         # topic -> messages written
        self._lock = threading.Lock()  # add_topic (node thread) vs write (recording thread)
        self._closed = False

    def known_type(self, msgtype: str) -> bool:
        """Whether the Jazzy typestore has this type (so its definition can go in the bag)."""
        return msgtype in self.typestore.fielddefs

    def add_topic(self, topic: str, msgtype: str, offered_qos=()):
        """Register a topic; returns its connection (what ``write`` takes)."""
        with self._lock:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                               offered_qos_profiles=list(offered_qos))
            self.counts[topic] = 0
        return conn

    def write(self, items) -> None:
        """Write ``(connection, stamp_ns, cdr_bytes)`` items, in order."""
        with self._lock:
            write, counts = self._writer.write, self.counts
            for conn, stamp, data in items:
                write(conn, stamp, data)
                counts[conn.topic] += 1

    def close(self) -> None:
        """The MCAP summary and ``metadata.yaml``: the bag is complete. Idempotent."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def clock_ns(cdr: bytes) -> int:
    """Nanoseconds of a serialised ``rosgraph_msgs/msg/Clock`` (4-byte CDR header, then
    ``int32 sec``, ``uint32 nanosec``), read without deserialising the message."""
    return stamp_to_ns(*struct.unpack_from("<iI" if cdr[1] == 1 else ">iI", cdr, 4))


class _Entry:
    """One recorded (or clock) subscription and what the recording thread keeps about it."""

    __slots__ = ("sub", "conn", "topic", "is_clock", "track", "last_seq", "lost")

    def __init__(self, sub, conn, topic, is_clock=False, track=True):
        self.sub, self.conn, self.topic, self.is_clock = sub, conn, topic, is_clock
        self.track = track        # one publisher: its sequence numbers reveal lost messages
        self.last_seq = None
        self.lost = 0


class Inbox:
    """Takes the messages straight from the subscriptions' queues and writes them to the bag.

    A thread of its own wakes every ``poll_period``, takes everything queued on every
    subscription (raw CDR bytes and the middleware's reception time), sorts the batch by
    reception, stamps each message with the node clock at its reception and writes the batch.
    Why not an executor callback per message: measured here, the EventsExecutor costs about
    48 us of CPU per message, taking a batch from the queue about 20 us; the loop shares the
    CPU with the recorder. The reception time comes from the middleware (system clock); with
    ``use_sim_time`` the stamp is the simulated time of the last ``/clock`` received before the
    message (the recorder's own ``/clock`` subscription, in the same sorted batch), which is
    what a node's clock would have read in a callback.

    Lost messages: on a topic with one publisher, a gap in its publication sequence numbers
    is counted (``lost``), so "recorded == published" is checked, not hoped for.
    """

    def __init__(self, sink: BagSink, poll_period: float, use_sim_time: bool, clock=None):
        self.sink = sink
        self.clock = clock         # a ROS clock to set to the simulated time after each batch
        if clock is not None:
            from rclpy.time import Time
            self._time = Time
        self.poll_period = poll_period
        self.use_sim_time = use_sim_time
        self.entries: tuple = ()   # replaced, never mutated: the thread reads it without a lock
        self.sim_now = 0           # ROS time before the first /clock, as rclpy has it
        self.last_stamp = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder-inbox", daemon=True)
        self._thread.start()

    def add(self, entry: _Entry) -> None:
        self.entries = self.entries + (entry,)

    @property
    def lost(self) -> int:
        return sum(e.lost for e in self.entries)

    def poll_once(self) -> int:
        """Take, stamp and write everything queued now; the number of messages written."""
        batch = []
        for e in self.entries:
            sub = e.sub
            while True:
                got = take_serialized(sub)
                if got is None:
                    break
                data, info = got
                batch.append((info.get("received_timestamp") or time.time_ns(),
                              0 if e.is_clock else 1, e, data,
                              info.get("publication_sequence_number")))
        if not batch:
            return 0
        batch.sort(key=lambda b: (b[0], b[1]))   # reception order; a /clock first on a tie
        out = []
        last = self.last_stamp
        for received, _, e, data, seq in batch:
            if e.is_clock:
                self.sim_now = clock_ns(data)
                if e.conn is None:
                    continue   # followed for the time, not recorded
            stamp = self.sim_now if self.use_sim_time else received
            if stamp < last:   # never backwards in the bag (a /clock reset, a batch edge)
                stamp = last
            last = stamp
            if e.track and seq:
                if e.last_seq is not None and seq > e.last_seq + 1:
                    e.lost += seq - e.last_seq - 1
                e.last_seq = seq
            out.append((e.conn, stamp, data))
        self.last_stamp = last
        self.sink.write(out)
        if self.clock is not None and self.sim_now:
            self.clock.set_ros_time_override(self._time(nanoseconds=self.sim_now))
        return len(out)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_period):
            self.poll_once()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def drain(self, timeout: float, quiet: float) -> int:
        """After ``stop``: keep taking until nothing came for ``quiet`` s (or ``timeout``), so
        a recorder that lags behind the loop finishes its backlog."""
        taken = 0
        start = last = time.monotonic()
        while True:
            n = self.poll_once()
            t = time.monotonic()
            if n:
                taken += n
                last = t
            elif t - last >= quiet:
                break
            else:
                time.sleep(min(self.poll_period, quiet / 4))
            if t - start >= timeout:
                break
        return taken


def lower_priority(increment: int, log=None, every_thread: bool = False) -> None:
    """Add ``increment`` to the nice value of the calling thread (and of threads it starts).

    Linux nice values are per thread. Called after the node exists, this leaves the middleware's
    receive threads (created with the node) at their priority, on purpose: they must keep pace
    with the loop, since a message the transport drops on a full queue is lost for good when its
    writer keeps only the last sample (the loop topics are KEEP_LAST 1). Only the Python side
    (executor, bag writer) yields; the deep subscription queues absorb its lag. With
    ``every_thread`` (``nice_middleware``) the threads that exist already get the same value:
    for lockstep, whose writers keep a deep history.
    """
    try:
        os.nice(increment)
        if every_thread:   # the threads that exist now: the middleware's, created with the node
            me = os.getpriority(os.PRIO_PROCESS, 0)
            for tid in os.listdir("/proc/self/task"):
                try:
                    os.setpriority(os.PRIO_PROCESS, int(tid), me)
                except (OSError, ValueError):
                    pass
    except OSError as exc:  # not permitted here: record at the normal priority
        if log is not None:
            log.warning(f"nice {increment} refused: {exc}")


# --- the node ---------------------------------------------------------------------------------

def _message_class(msgtype: str):
    """The Python message class of ``pkg/msg/Name``, or None when it is not installed."""
    try:
        pkg, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        return None


def _register_from_share(typestore, msgtype: str) -> bool:
    """Teach the typestore a type it lacks from the installed ``.msg`` file, if any."""
    try:
        from ament_index_python.packages import get_package_share_directory
        from rosbags.typesys import get_types_from_msg

        pkg, kind, name = msgtype.split("/")
        path = os.path.join(get_package_share_directory(pkg), kind, f"{name}.msg")
        with open(path, encoding="utf-8") as fh:
            typestore.register(get_types_from_msg(fh.read(), msgtype))
        return msgtype in typestore.fielddefs
    except Exception:  # no share folder, nested unknown types, ...: not recordable
        return False


NODE_NAME = "recorder"
DIAGNOSTICS_PERIOD_S = 1.0
DRAIN_QUIET_S = 0.1          # at exit: the backlog is done when nothing came for this long
CLOCK_TOPIC = "/clock"


def make_node(**kwargs):
    """The recorder node (a factory, so that importing this module needs no rclpy: the schema
    is read by tools that have no ROS)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import ReliabilityPolicy
    from std_msgs.msg import Bool

    from piezo_control.ros import compat
    from piezo_control.ros.clock import steady_clock
    from piezo_control.ros.diagnostics import OK, WARN, Diagnostics, guarded
    from piezo_control.ros.parameters import SchemaParameters, StartupError
    from piezo_control.ros.qos import latched_qos

    class RecorderNode(Node):
        """Discovers the configured topics, subscribes (raw) as they appear, records them."""

        def __init__(self):
            super().__init__(NODE_NAME, **kwargs)
            self.params = SchemaParameters(self, RECORDER)   # all read-only: no run-time change
            self.config = RECORDER.build(self.params.values)
            self._closed = True   # until the bag exists
            self._pending = {}    # resolved name -> configured name
            for name in self.config.topics:
                try:
                    self._pending[self.resolve_topic_name(name)] = name
                except Exception as exc:  # rclpy raises several types for an invalid name
                    raise StartupError(f"invalid parameter topics={list(self.config.topics)!r}: "
                                       f"{name!r} is not a valid topic name ({exc})") from None
            self.use_sim_time = bool(self.get_parameter("use_sim_time").value)
            if self.use_sim_time:
                # rclpy's time source is a second subscription to every /clock message with a
                # Python callback in the executor (a third of the recorder's CPU in lockstep);
                # the inbox follows /clock anyway and sets this node's clock from it
                compat.detach_time_source(self)
            self._clock_topic = self.resolve_topic_name(CLOCK_TOPIC)
            # The sim-time clock is followed on its own subscription (unless recorded anyway).
            self._clock_pending = self.use_sim_time and self._clock_topic not in self._pending
            if self.config.nice:
                lower_priority(self.config.nice, self.get_logger(),
                               every_thread=self.config.nice_middleware)
            try:
                self.sink = BagSink(self.config.output or default_output())
            except RecorderError as exc:
                raise StartupError(str(exc)) from None
            self._closed = False
            # The subscriptions live on a node no executor spins: the inbox thread takes their
            # messages in batches (see Inbox). No remapping: it gets resolved names.
            self.inbox_node = rclpy.create_node(
                f"{self.get_name()}_inbox", namespace=self.get_namespace(),
                context=self.context, use_global_arguments=False,
                start_parameter_services=False, enable_rosout=False)
            self.inbox = Inbox(self.sink, self.config.poll_period, self.use_sim_time,
                               clock=self.get_clock() if self.use_sim_time else None)
            self.subs: dict = {}     # topic -> (subscription, reliable?)
            self._warned: set = set()
            self.ready = False
            self._polls = 0
            # ~/ready (latched): true once every topic is subscribed and matched to every
            # publisher the graph shows. A lockstep loop that must lose nothing waits for it
            # before its first sample (the recorder is not part of the loop, so nothing else
            # tells the plant that the recorder is listening).
            self.pub_ready = self.create_publisher(Bool, "~/ready", latched_qos())
            self.pub_ready.publish(Bool(data=False))
            self.get_logger().info(
                f"recording into {self.sink.path}"
                + (" (sim time)" if self.use_sim_time else "") + ": waiting for "
                + ", ".join(sorted(self._pending)))
            self._discover()
            # Steady clock: with use_sim_time the node clock stands still until /clock runs,
            # and the topics must be subscribed before the loop starts.
            self._timer = self.create_timer(self.config.discovery_period,
                                            guarded(self, self._discover), clock=steady_clock())
            self.diagnostics = Diagnostics(self, DIAGNOSTICS_PERIOD_S, "recorder", self._report,
                                           task="recording")

        # -- discovery --------------------------------------------------------------------
        def _discover(self) -> None:
            if self._pending or self._clock_pending:
                graph = dict(self.get_topic_names_and_types())
                wanted = list(self._pending) + ([self._clock_topic] if self._clock_pending
                                                else [])
                for topic in wanted:
                    types = graph.get(topic)
                    if not types:
                        continue
                    pubs = self.get_publishers_info_by_topic(topic)
                    if not pubs:
                        continue  # wait for a publisher: its QoS decides the subscription's
                    if topic in self._pending:
                        self._subscribe(topic, types, pubs)
                    else:
                        self._follow_clock(pubs)
            self._polls += 1
            if self._polls % 10 == 0:  # a rarer, costlier look at every publisher's QoS
                self._check_publishers()
            if (not self.ready and not self._pending and not self._clock_pending
                    and self._all_matched()):
                self.ready = True
                self.pub_ready.publish(Bool(data=True))
                self.get_logger().info("ready: every topic subscribed and matched")

        def _all_matched(self) -> bool:
            for topic, (sub, _) in self.subs.items():
                on_graph = self.count_publishers(topic)
                if on_graph < 1 or sub.get_publisher_count() < on_graph:
                    return False
            return True

        def _subscribe(self, topic, types, pubs) -> None:
            log = self.get_logger()
            msgtype = types[0]
            if len(types) > 1:
                log.warning(f"{topic}: several types on the graph {types}; recording {msgtype}")
            cls = _message_class(msgtype)
            if cls is None or not (self.sink.known_type(msgtype)
                                   or _register_from_share(self.sink.typestore, msgtype)):
                log.error(f"{topic}: type {msgtype} is unknown here (not installed or not in the "
                          "Jazzy typestore): not recorded")
                del self._pending[topic]
                return
            pubs = [p for p in pubs if p.topic_type == msgtype]
            expected = self.sink.typestore.hash_rihs01(msgtype)
            for p in pubs:
                h = p.topic_type_hash
                got = f"RIHS0{h.version}_{h.value.hex()}" if h.version > 0 else None
                if got and got != expected:
                    log.warning(f"{topic}: publisher {p.node_name} has type hash {got}, the "
                                f"typestore's {msgtype} is {expected}: definitions differ")
            offered = [p.qos_profile for p in pubs]
            qos = adapt_qos(offered, self.config.qos_depth)
            conn = self.sink.add_topic(topic, msgtype, [to_bag_qos(q) for q in offered])
            sub = self.inbox_node.create_subscription(cls, topic, _never_called, qos, raw=True)
            self.subs[topic] = (sub, qos.reliability == ReliabilityPolicy.RELIABLE)
            self.inbox.add(_Entry(sub, conn, topic, is_clock=(topic == self._clock_topic),
                                  track=len(pubs) == 1))
            del self._pending[topic]
            log.info(f"subscribed to {topic} [{msgtype}] ({_describe(qos)}; "
                     f"{len(pubs)} publisher{'s' if len(pubs) != 1 else ''})")
            if not self._pending:
                log.info("all topics subscribed")

        def _follow_clock(self, pubs) -> None:
            from rosgraph_msgs.msg import Clock
            qos = adapt_qos([p.qos_profile for p in pubs], self.config.qos_depth)
            sub = self.inbox_node.create_subscription(Clock, self._clock_topic, _never_called,
                                                      qos, raw=True)
            self.inbox.add(_Entry(sub, None, self._clock_topic, is_clock=True, track=False))
            self._clock_pending = False
            self.get_logger().info(f"following {self._clock_topic} for the stamps "
                                   f"({_describe(qos)})")

        def _check_publishers(self) -> None:
            for e in self.inbox.entries:
                if e.conn is None:
                    continue
                pubs = self.get_publishers_info_by_topic(e.topic)
                if len(pubs) != 1:
                    e.track = False   # several writers: their sequence numbers interleave
                reliable = self.subs[e.topic][1]
                if not reliable or e.topic in self._warned:
                    continue
                for p in pubs:
                    if p.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                        self._warned.add(e.topic)
                        self.get_logger().warning(
                            f"{e.topic}: a best-effort publisher ({p.node_name}) appeared after "
                            "the reliable subscription was made: its messages are not recorded")
                        break

        def _report(self):
            lost = self.inbox.lost
            values = [("bag", self.sink.path), ("ready", self.ready),
                      ("messages", self.sink.total), ("lost", lost),
                      ("waiting_for", ", ".join(sorted(self._pending)))]
            values += [(f"count {t}", n) for t, n in sorted(self.sink.counts.items())]
            if lost:
                return WARN, f"{lost} messages lost (publication sequence gaps)", values
            if self._pending:
                return WARN, f"waiting for {len(self._pending)} topic(s)", values
            return OK, f"recording {len(self.subs)} topics", values

        # -- exit -------------------------------------------------------------------------
        def _finish(self) -> str | None:
            """Stop the inbox, take the backlog, close the bag (once); the closing summary, or
            None when already closed. Runs after the executor stopped; the context is usually
            shut down by then (no rosout), so the summary is printed, not logged."""
            if self._closed:
                return None
            self._closed = True
            taken = 0
            try:
                self.inbox.stop()
                taken = self.inbox.drain(self.config.drain_timeout, DRAIN_QUIET_S)
            except Exception as exc:  # never lose the bag over the drain
                _say(f"could not take the last messages: {type(exc).__name__}: {exc}")
            try:
                self.sink.close()
            except Exception as exc:
                _say(f"could not close the bag {self.sink.path}: {type(exc).__name__}: {exc}")
                raise
            counts = ", ".join(f"{t}: {n}" for t, n in sorted(self.sink.counts.items()))
            missing = ", ".join(sorted(self._pending))
            lost = self.inbox.lost
            return (f"bag closed: {self.sink.path} ({self.sink.total} messages"
                    f"{f', {taken} taken at exit' if taken else ''}; {counts or 'no topic'})"
                    + (f"; LOST {lost} (publication sequence gaps)" if lost else "; none lost")
                    + (f"; never appeared: {missing}" if missing else ""))

        def exit_report(self) -> str | None:
            """``piezo_control.ros.process.main`` calls this after spinning and logs it."""
            return self._finish()

        def destroy_node(self):
            # The bag is closed here at the latest (whatever the runner calls first): the
            # subscriptions must still exist for the drain.
            text = self._finish()
            if text:
                _say(text)
            inbox_node = getattr(self, "inbox_node", None)
            if inbox_node is not None:
                inbox_node.destroy_node()
            return super().destroy_node()

    return RecorderNode()


def _never_called(_msg) -> None:  # pragma: no cover - the inbox node is never spun
    """Callback of the recorded subscriptions: their messages are taken by the inbox thread."""


def _say(text: str) -> None:
    print(f"[{NODE_NAME}] {text}", file=sys.stderr, flush=True)


def main(args=None) -> int:
    """Entry point: record until SIGINT/SIGTERM, close the bag, exit 0 (2 on a bad start)."""
    from piezo_control.ros.process import main as run_main
    return run_main(make_node, NODE_NAME, args, schemas=[RECORDER])


if __name__ == "__main__":
    sys.exit(main())
