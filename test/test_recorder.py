"""The recorder: an ordinary rosbag2 v9 MCAP bag, bytes unchanged, nothing lost, clean exits."""

import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("rosbags")
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from conftest import NodeProcess, Probe, lockstep_args, node_env  # noqa: E402  (shared ROS helpers)
from piezo_control.interfaces import names  # noqa: E402
from piezo_control.interfaces.messages import BadInput, recorded_counts  # noqa: E402
from piezo_control.nodes import recorder  # noqa: E402
from piezo_control.recording import bag as recording_bag  # noqa: E402
from piezo_control.recording import inbox as recording_inbox  # noqa: E402
from piezo_control.recording import schema as recording_schema  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TS = get_typestore(Stores.ROS2_JAZZY)


RECORDER_MOD = "piezo_control.nodes.recorder"
PLANT_MOD = "piezo_sim.nodes.plant"


def ros_args(*params):
    args = ["--ros-args"]
    for p in params:
        args += ["-p", p]
    return args


def wait_for_text(proc, text, timeout=20.0):
    """Wait until ``text`` is in the process' stderr (where rclpy logs go)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in proc.stderr():
            return
        if not proc.alive():
            break
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not seen from {proc.name} (alive={proc.alive()}):\n"
                         + proc.stderr())


# A small publisher standing in for the loop: a reliable JointState on `position` (like the
# plant), a best-effort Float64 on `voltage`, and /clock before every sample (lockstep sim time).
PUBLISHER = r"""
import sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from rosgraph_msgs.msg import Clock
n_msgs = int(sys.argv[1])
rclpy.init()
node = rclpy.create_node('fake_loop')
keep_all = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
pos = node.create_publisher(JointState, 'position', keep_all)
volt = node.create_publisher(Float64, 'voltage',
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
clock = node.create_publisher(Clock, '/clock', keep_all)
deadline = time.monotonic() + 20
while (pos.get_subscription_count() < 1 or volt.get_subscription_count() < 1
       or clock.get_subscription_count() < 1) and time.monotonic() < deadline:
    time.sleep(0.02)
time.sleep(0.5)  # let the reader side finish matching too (best effort drops until then)
first = open(sys.argv[2], 'rb').read()  # sample 0, pre-serialised by the test
for k in range(n_msgs):
    t_ns = (k + 1) * 400000
    c = Clock(); c.clock.sec, c.clock.nanosec = divmod(t_ns, 10**9)
    clock.publish(c)
    m = JointState(); m.header.stamp = c.clock; m.name = ['x']; m.position = [k * 1e-9]
    pos.publish(first if k == 0 else m)
    volt.publish(Float64(data=float(k)))
    time.sleep(0.0005)
time.sleep(0.5)
"""


def marked_first_sample():
    """CDR of the fake loop's sample 0 with every padding byte set to 0xAB.

    Any deserialise/re-serialise on the way to disk writes zero padding, so finding these exact
    bytes in the bag proves the recorder wrote what came off the wire. A padding byte is one
    whose value does not change the deserialised message.
    """
    import numpy as np

    t = TS.types
    stamp = t["builtin_interfaces/msg/Time"](sec=0, nanosec=400000)
    m = t["sensor_msgs/msg/JointState"](
        header=t["std_msgs/msg/Header"](stamp=stamp, frame_id=""),
        name=["x"], position=np.array([0.0]), velocity=np.array([]), effort=np.array([]))
    raw = bytearray(TS.serialize_cdr(m, "sensor_msgs/msg/JointState"))
    ref = TS.deserialize_cdr(bytes(raw), "sensor_msgs/msg/JointState")
    padding = []
    for i in range(4, len(raw)):  # after the 4-byte encapsulation header
        probe = bytearray(raw)
        probe[i] = 0xAB
        try:
            same = repr(TS.deserialize_cdr(bytes(probe), "sensor_msgs/msg/JointState")) == repr(ref)
        except Exception:
            same = False
        if same:
            padding.append(i)
    assert padding, "a JointState with a 1-char name has padding"
    for i in padding:
        raw[i] = 0xAB
    return bytes(raw)

N_MSGS = 400


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory, domain_allocator):
    """Record the fake loop once; the tests below each check one property of the result."""
    tmp = tmp_path_factory.mktemp("rec")
    domain = domain_allocator()
    bag = tmp / "nested" / "folders" / "bag"
    rec = NodeProcess(RECORDER_MOD, ros_args(f"output:={bag}", "topics:=[position, voltage]",
                                             "use_sim_time:=true"), domain, tmp, "recorder")
    probe = Probe(domain)
    try:
        from std_msgs.msg import UInt64MultiArray
        from piezo_control.ros.qos import latched_qos
        counts = []       # (time received, ~/recorded message)
        probe.node.create_subscription(
            UInt64MultiArray, names.node_topic("/", names.RECORDER, names.RECORDED_COUNTS),
            lambda m: counts.append((time.monotonic(), m)), latched_qos())
        wait_for_text(rec, "recording into")
        first = tmp / "first.cdr"
        first.write_bytes(marked_first_sample())
        pub = subprocess.run([sys.executable, "-c", PUBLISHER, str(N_MSGS), str(first)],
                             env=node_env(domain), capture_output=True, text=True, timeout=60)
        assert pub.returncode == 0, pub.stderr
        probe.spin_until(lambda: counts and recorded_counts(counts[-1][1]).get("voltage", 0)
                         >= N_MSGS, 30, "~/recorded to count every message")
        stopped_at = time.monotonic()
        rc, _ = rec.stop(signal.SIGTERM)   # the graph run below stops its recorder with SIGINT
        probe.spin_for(1.0)   # what the recorder sent before it ended is still takeable
    finally:
        if rec.alive():
            rec.proc.kill()
        probe.close()
    return dict(bag=str(bag), rc=rc, log=rec.stderr(), first=first.read_bytes(),
                counts=counts, stopped_at=stopped_at)


def _messages(bag):
    with Reader(bag) as r:
        return [(c.topic, t, raw) for c, t, raw in r.messages()]


def test_sigterm_exits_0_and_closes_the_bag(fake_run):
    assert fake_run["rc"] == 0, fake_run["log"]
    assert "Traceback" not in fake_run["log"]
    assert "bag closed" in fake_run["log"]


def test_parent_folders_are_created_and_the_bag_is_mcap_v9(fake_run):
    import yaml
    meta = yaml.safe_load(open(os.path.join(fake_run["bag"], "metadata.yaml")))
    info = meta["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["bag_0.mcap"]
    with Reader(fake_run["bag"]) as r:
        assert {c.topic: c.msgtype for c in r.connections} == {
            "/position": "sensor_msgs/msg/JointState", "/voltage": "std_msgs/msg/Float64"}
        assert {c.digest for c in r.connections} == {
            TS.hash_rihs01("sensor_msgs/msg/JointState"), TS.hash_rihs01("std_msgs/msg/Float64")}


def test_every_published_message_is_recorded(fake_run):
    msgs = _messages(fake_run["bag"])
    counts = {t: sum(1 for m in msgs if m[0] == t) for t in ("/position", "/voltage")}
    assert counts == {"/position": N_MSGS, "/voltage": N_MSGS}


def test_the_cdr_bytes_are_written_unchanged(fake_run):
    first = next(raw for topic, _, raw in _messages(fake_run["bag"]) if topic == "/position")
    assert bytes(first) == fake_run["first"]  # what the publisher's rclpy serialised


def test_timestamps_are_monotonic(fake_run):
    stamps = [t for _, t, _ in _messages(fake_run["bag"])]
    assert stamps == sorted(stamps)


def test_timestamps_are_the_sim_time_at_reception(fake_run):
    # sample k went out right after /clock = (k + 1) * 0.4 ms: the node clock reads that when
    # the sample arrives (a tick less if that /clock came late, more if the sample was resent)
    got = [(t, round(TS.deserialize_cdr(raw, "sensor_msgs/msg/JointState").position[0] * 1e9))
           for topic, t, raw in _messages(fake_run["bag"]) if topic == "/position"]
    assert [k for _, k in got] == list(range(N_MSGS))
    assert all(k * 400_000 <= t <= N_MSGS * 400_000 for t, k in got)


def test_offered_qos_is_recorded_and_followed(fake_run):
    with Reader(fake_run["bag"]) as r:
        qos = {c.topic: c.ext.offered_qos_profiles for c in r.connections}
    assert [q.reliability.name for q in qos["/position"]] == ["RELIABLE"]
    assert [q.reliability.name for q in qos["/voltage"]] == ["BEST_EFFORT"]
    log = fake_run["log"]
    assert "subscribed to /position [sensor_msgs/msg/JointState] (reliable" in log
    assert "subscribed to /voltage [std_msgs/msg/Float64] (best_effort" in log


def test_the_mcap_reader_reads_the_bag(fake_run):
    from mcap.reader import make_reader

    path = os.path.join(fake_run["bag"], "bag_0.mcap")
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        log_times, topics, sequences = [], [], []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            log_times.append(message.log_time)
            topics.append(channel.topic)
            if channel.topic == "/position":
                sequences.append(message.sequence)
    assert schemas == {"sensor_msgs/msg/JointState", "std_msgs/msg/Float64"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert topics.count("/position") == N_MSGS and topics.count("/voltage") == N_MSGS
    assert log_times == sorted(log_times)
    assert summary.statistics.message_count == 2 * N_MSGS
    # each message's publication sequence number: one writer's, without a gap
    assert sequences == list(range(sequences[0], sequences[0] + N_MSGS)) and sequences[0] > 0


def _declared_hash(msgtype):
    """The RIHS01 hash the installed message package declares (share/<pkg>/msg/<Name>.json)."""
    import json
    pkg, kind, name = msgtype.split("/")
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    path = next(p for p in (os.path.join(prefix, "share", pkg, kind, f"{name}.json")
                            for prefix in prefixes + [sys.prefix]) if os.path.isfile(p))
    with open(path, encoding="utf-8") as fh:
        hashes = json.load(fh)["type_hashes"]
    return next(h["hash_string"] for h in hashes if h["type_name"] == msgtype)


def test_metadata_yaml_says_what_ros2_bag_record_on_jazzy_writes(fake_run):
    import yaml
    info = yaml.safe_load(open(os.path.join(fake_run["bag"], "metadata.yaml")))[
        "rosbag2_bagfile_information"]
    assert info["ros_distro"] == "jazzy"
    hashes = {t["topic_metadata"]["type"]: t["topic_metadata"]["type_description_hash"]
              for t in info["topics_with_message_count"]}
    assert hashes == {m: _declared_hash(m) for m in ("sensor_msgs/msg/JointState",
                                                      "std_msgs/msg/Float64")}
    with Reader(fake_run["bag"]) as r:
        assert r.ros_distro == "jazzy"


def test_mcap_channels_and_metadata_record_say_what_rosbag2_on_jazzy_writes(fake_run):
    # rosbag2_storage_mcap (Jazzy): channel metadata offered_qos_profiles + topic_type_hash, and
    # a metadata record "rosbag2" whose ROS_DISTRO key is the distribution
    from mcap.reader import make_reader
    with open(os.path.join(fake_run["bag"], "bag_0.mcap"), "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    for channel in summary.channels.values():
        msgtype = summary.schemas[channel.schema_id].name
        assert set(channel.metadata) == {"offered_qos_profiles", "topic_type_hash"}
        assert channel.metadata["topic_type_hash"] == _declared_hash(msgtype)
    assert records["rosbag2"]["ROS_DISTRO"] == "jazzy"
    assert "ros_distro: jazzy" in records["rosbag2"]["serialized_metadata"]


def test_recorded_counts_are_published_and_end_with_the_bags(fake_run):
    with Reader(fake_run["bag"]) as r:
        in_bag = {t.lstrip("/"): info.msgcount for t, info in r.topics.items()}
    assert in_bag == {"position": N_MSGS, "voltage": N_MSGS}
    msgs = [m for _, m in fake_run["counts"]]
    assert msgs, "no ~/recorded message"
    for m in msgs:   # the contract: one label per topic, size 1, sorted
        assert [d.size for d in m.layout.dim] == [1] * len(m.data)
        assert [d.label for d in m.layout.dim] == sorted(d.label for d in m.layout.dim)
    assert recorded_counts(msgs[-1]) == in_bag
    # counts never decrease, and the last word came after the stop (the bag closed)
    seen = [recorded_counts(m).get("position", 0) for m in msgs]
    assert seen == sorted(seen)
    assert fake_run["counts"][-1][0] >= fake_run["stopped_at"]


def test_recorded_labels_are_relative_to_the_recorders_namespace():
    m = recorder.counts_message({"/x/position": 3, "/x/piezo_plant/ground_truth": 4,
                                 "/diagnostics": 2}, "/x")
    assert recorded_counts(m) == {"position": 3, "piezo_plant/ground_truth": 4,
                                  "/diagnostics": 2}
    assert recorded_counts(recorder.counts_message({"/position": 1}, "/")) == {"position": 1}


def test_recorded_counts_refuses_a_layout_that_breaks_the_contract():
    m = recorder.counts_message({"/position": 1, "/voltage": 2}, "/")
    m.data = [1]
    with pytest.raises(BadInput, match="recorded counts layout"):
        recorded_counts(m)
    m = recorder.counts_message({"/position": 1}, "/")
    m.layout.dim[0].size = 2
    with pytest.raises(BadInput):
        recorded_counts(m)


def test_an_existing_output_is_refused(tmp_path, node_procs):
    existing = tmp_path / "bag"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    proc = node_procs(RECORDER_MOD, *ros_args(f"output:={existing}"), name="recorder")
    assert proc.wait_exit(30) == 2
    text = proc.stderr()
    assert "Traceback" not in text
    assert text.strip().splitlines() == [
        f"recorder: output {str(existing)!r} exists already: refusing to overwrite it "
        "(choose another output or remove it)"]
    assert os.listdir(existing) == ["keep.txt"]


def test_a_recorder_that_saw_no_topic_leaves_an_empty_complete_bag(tmp_path, node_procs):
    bag = tmp_path / "bag"
    proc = node_procs(RECORDER_MOD, *ros_args(f"output:={bag}", "topics:=[nobody_publishes]"),
                      name="recorder")
    wait_for_text(proc, "recording into")
    assert proc.stop(signal.SIGINT)[0] == 0
    with Reader(bag) as r:  # no topic appeared: an empty, complete bag
        assert r.message_count == 0
    assert "never appeared: /nobody_publishes" in proc.stderr()


def test_a_bad_parameter_is_one_line_and_exit_2(tmp_path, node_procs):
    proc = node_procs(RECORDER_MOD, *ros_args("discovery_period:=0.0",
                                              f"output:={tmp_path / 'b'}"), name="recorder")
    assert proc.wait_exit(30) == 2
    text = proc.stderr()
    assert "Traceback" not in text
    assert text.strip().splitlines() == [
        "recorder: invalid parameter discovery_period=0.0: must be in [0.001, 60]"]
    assert not (tmp_path / "b").exists()


# --- a real lockstep graph ---------------------------------------------------------------------

# The plant starts its lockstep run once the loop is connected and, with lockstep_wait_for, once
# the recorder's latched ~/ready says it has subscribed to and matched every topic and /clock:
# the recorder then has every sample, and its sim-time clock runs from the first.
GRAPH_STEPS = 400   # 0.16 s: the initial dwell and the start of the first move
GRAPH_TOPICS = ("/position", "/setpoint", "/voltage", "/robust_adaptive_controller/state",
                "/piezo_plant/ground_truth")
# what the lockstep nodes publish in GRAPH_STEPS samples (see test_graph_run_records_...): the
# setpoint messages are lockstep_setpoints(400)[0] = 1 + (400 - 1) // 8 = 50 (8 points each,
# the first 17)
GRAPH_COUNTS = dict({t: GRAPH_STEPS for t in GRAPH_TOPICS}, **{"/setpoint": 50})


def resent(run) -> int:
    """How often the graph run's plant sent sample 0 again (its warning, once a copy)."""
    return run["logs"]["plant"].count("sending it again")


def check_graph_counts(counts, run) -> None:
    """``counts`` (topic -> messages) are what the lockstep nodes published: GRAPH_COUNTS, plus
    the copies of a resent sample 0. The plant sends /clock and the position of sample 0 again
    when it is unanswered for a second (an endpoint that matched late; its warning "sending it
    again"); the controller answers each copy it got and the trajectory may send its first
    batch again on the repeated /clock."""
    extra = resent(run)
    got = {t: counts.get(t) for t in GRAPH_TOPICS}
    assert got["/position"] == GRAPH_STEPS + extra, (got, extra)
    for t in ("/voltage", "/setpoint"):
        assert GRAPH_COUNTS[t] <= got[t] <= GRAPH_COUNTS[t] + extra, (got, extra)
    for t in ("/robust_adaptive_controller/state", "/piezo_plant/ground_truth"):
        assert got[t] == GRAPH_COUNTS[t], (got, extra)


GRAPH_SPLIT_S = 0.05


def _node_args(*params):
    return ["--ros-args", "--params-file", os.path.join(ROOT, "config", "paper.yaml"),
            "-p", "use_sim_time:=true", *[a for p in params for a in ("-p", p)]]


@pytest.fixture(scope="module")
def graph_run(tmp_path_factory, domain_allocator):
    """The three loop nodes in lockstep and the recorder, recorded once for the tests below:
    split every 0.05 simulated s (0.16 s in all: four files) with lz4 chunks, so that every
    reader below reads a split, compressed bag."""
    if not all(os.path.exists(os.path.join(ROOT, f)) for f in
               ("piezo_sim/nodes/plant.py", "piezo_control/nodes/controller.py",
                "piezo_control/nodes/trajectory.py", "config/paper.yaml")):
        pytest.skip("the loop nodes are not there yet")
    tmp = tmp_path_factory.mktemp("graph")
    domain = domain_allocator()
    bag = tmp / "bag"
    rec = NodeProcess(RECORDER_MOD, ros_args(f"output:={bag}", "use_sim_time:=true",
                                             f"max_bag_duration:={GRAPH_SPLIT_S}",
                                             "compression:=lz4"), domain, tmp, "recorder")
    procs = {}
    try:
        wait_for_text(rec, "recording into")
        procs["controller"] = NodeProcess("piezo_control.nodes.controller", _node_args(
            *lockstep_args("robust_adaptive_controller")), domain, tmp, "controller")
        procs["trajectory"] = NodeProcess("piezo_control.nodes.trajectory", _node_args(
            *lockstep_args("trajectory_publisher")), domain, tmp, "trajectory")
        procs["plant"] = NodeProcess(PLANT_MOD, _node_args(
            *lockstep_args("piezo_plant", GRAPH_STEPS), "lockstep_wait_for:=recorder/ready"),
            domain, tmp, "plant")
        wait_for_text(procs["plant"], f"{GRAPH_STEPS} samples done", timeout=100)
        time.sleep(0.3)   # the last answer (voltage, state) may still be on its way
        # The recorder first (either order works): it takes its backlog, then closes the bag.
        codes = {"recorder": rec.stop()[0]}
        codes.update({name: p.stop()[0] for name, p in reversed(list(procs.items()))})
    finally:
        for p in list(procs.values()) + [rec]:
            if p.alive():
                p.proc.kill()
    logs = {name: p.stderr() for name, p in procs.items()}
    logs["recorder"] = rec.stderr()
    return dict(bag=str(bag), codes=codes, logs=logs, out=str(tmp / "analysis"))


def test_graph_run_every_node_exits_0(graph_run):
    assert graph_run["codes"] == {"plant": 0, "trajectory": 0, "controller": 0, "recorder": 0}, \
        graph_run["logs"]


def test_graph_run_records_every_published_message(graph_run):
    # in lockstep the plant publishes exactly `steps` samples; the controller answers each with
    # one voltage and one state; the trajectory sends its points ahead, 8 to a message: the
    # 409 points of 50 messages, of which 9 for samples that never come
    with Reader(graph_run["bag"]) as r:
        counts = {t: info.msgcount for t, info in r.topics.items()}
    check_graph_counts(counts, graph_run)
    assert counts.get("/diagnostics", 0) >= 1


def test_graph_run_stamps_are_monotonic_sim_time(graph_run):
    with Reader(graph_run["bag"]) as r:
        conns = [c for c in r.connections if c.topic == "/position"]
        bag_t, stamps = [], []
        for c, t, raw in r.messages(connections=conns):
            bag_t.append(t)
            h = TS.deserialize_cdr(raw, c.msgtype).header.stamp
            stamps.append(h.sec * 10**9 + h.nanosec)
    copies = resent(graph_run)        # of sample 0
    assert stamps == [0] * copies + [k * 400_000 for k in range(GRAPH_STEPS)]
    assert bag_t == sorted(bag_t)
    stamps, bag_t = stamps[copies:], bag_t[copies:]
    # The plant publishes the sample stamped t_k, then /clock = t_k: the recorder's clock reads
    # t_(k-1) or t_k when the sample arrives (two topics, no order between them), less if its
    # /clock reader is behind on a loaded machine, more if the sample had to be repaired
    # (reliable resend). Sim time, never past the run's end; behind by more than one tick only
    # now and then.
    assert all(0 <= t <= (GRAPH_STEPS - 1) * 400_000 for t in bag_t)
    behind = [s - t for s, t in zip(stamps, bag_t) if s - t > 400_000]
    assert len(behind) <= GRAPH_STEPS // 10, behind[:20]


def test_every_nodes_reports_are_stamped_in_sim_time(graph_run):
    # rclpy's time source is detached in the recorder (its /clock is followed by the inbox), the
    # plant (it is the clock) and the trajectory node (its own /clock subscription): their node
    # clocks must still read simulated time, not the system clock
    with Reader(graph_run["bag"]) as r:
        conns = [c for c in r.connections if c.topic == "/diagnostics"]
        stamps = {}
        for c, _, raw in r.messages(connections=conns):
            m = TS.deserialize_cdr(raw, c.msgtype)
            for st in m.status:
                stamps.setdefault(st.name.split(":")[0], []).append(
                    m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
    assert {"recorder", "piezo_plant", "trajectory_publisher"} <= set(stamps), stamps
    for name, ts in stamps.items():
        assert all(0 <= t <= (GRAPH_STEPS - 1) * 400_000 for t in ts), (name, ts)


def test_graph_run_is_split_as_rosbag2_splits(graph_run):
    import yaml
    info = yaml.safe_load(open(os.path.join(graph_run["bag"], "metadata.yaml")))[
        "rosbag2_bagfile_information"]
    names = [f"bag_{i}.mcap" for i in range(4)]   # 0.16 s of stamps, a file per 0.05 s
    assert info["relative_file_paths"] == names
    assert [f["path"] for f in info["files"]] == names
    assert sorted(n for n in os.listdir(graph_run["bag"]) if n != "metadata.yaml") == names
    assert sum(f["message_count"] for f in info["files"]) == info["message_count"]
    for f in info["files"][:-1]:
        assert f["duration"]["nanoseconds"] < GRAPH_SPLIT_S * 1e9
    starts = [f["starting_time"]["nanoseconds_since_epoch"] for f in info["files"]]
    assert starts == sorted(starts)


def test_graph_run_is_readable_by_the_mcap_reader(graph_run):
    from mcap.reader import make_reader
    counts, total, compressions = {}, 0, set()
    for name in sorted(os.listdir(graph_run["bag"])):
        if not name.endswith(".mcap"):
            continue
        with open(os.path.join(graph_run["bag"], name), "rb") as fh:
            reader = make_reader(fh)
            for _, channel, _ in reader.iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
            summary = reader.get_summary()
            total += summary.statistics.message_count
            compressions |= {c.compression for c in summary.chunk_indexes}
    check_graph_counts(counts, graph_run)
    assert total == sum(counts.values())
    assert compressions == {"lz4"}


def test_graph_runs_split_compressed_bag_is_read_by_identify_and_replay(graph_run):
    from bench import replay
    from piezo_control.identification.data import load_response
    t, v, x, _ = load_response(graph_run["bag"])
    assert len(t) == len(v) == len(x) == GRAPH_STEPS
    data = replay.read(graph_run["bag"])
    assert len(data["t_ns"]) == GRAPH_STEPS      # a controller state per sample, every file
    assert len(data["positions"]) == GRAPH_STEPS + resent(graph_run)


def test_graph_run_analysis_equals_the_in_process_run(graph_run):
    from piezo_control.analysis import analyze
    from piezo_sim.core.loop import Config, run
    ref = run(Config.from_yaml(os.path.join(ROOT, "config", "paper.yaml")), steps=GRAPH_STEPS,
              record_terms=True).metrics
    data = analyze.load_bag(graph_run["bag"])
    m = analyze.compute_metrics(data)
    for key in ("max_abs_error_motion_m", "rms_error_motion_m", "max_abs_error_steady_m",
                "rms_error_steady_m"):
        assert abs(m[key] - ref[key]) <= 1e-12, key
    for key in ("samples", "motion_samples", "steady_samples", "saturated_samples",
                "max_voltage_v", "min_voltage_v"):
        assert m[key] == ref[key], key
    figs = analyze.write_outputs(data, m, graph_run["out"])
    for key in analyze.FIGURE_FILES:
        assert os.path.getsize(figs[key]) > 10_000


# --- pure parts (no graph) ---------------------------------------------------------------------

def _profile(reliable, latched):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


@pytest.mark.parametrize("offered, reliable, latched", [
    ([(True, False)], True, False),                  # one reliable publisher
    ([(True, False), (False, False)], False, False),  # one best effort: all best effort
    ([(True, True), (True, True)], True, True),      # all transient local
    ([(True, True), (True, False)], True, False),    # one volatile: volatile
])
def test_subscription_qos_follows_ros2_bag_record(offered, reliable, latched):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
    q = recorder.adapt_qos([_profile(*o) for o in offered], depth=1000)
    assert (q.reliability == ReliabilityPolicy.RELIABLE) is reliable
    assert (q.durability == DurabilityPolicy.TRANSIENT_LOCAL) is latched
    assert (q.history, q.depth) == (HistoryPolicy.KEEP_LAST, 1000)


def test_qos_profile_to_bag_metadata():
    from rclpy.duration import Duration
    p = _profile(True, True)
    p.deadline = Duration(seconds=1, nanoseconds=5)
    q = recording_bag.to_bag_qos(p)
    assert (q.history.name, q.depth, q.reliability.name, q.durability.name) == (
        "KEEP_LAST", 1, "RELIABLE", "TRANSIENT_LOCAL")
    assert (q.deadline.sec, q.deadline.nsec) == (1, 5)


def test_schema_defaults_are_the_six_topics():
    assert recording_schema.RECORDER.defaults()["topics"] == (
        "position", "setpoint", "voltage", "robust_adaptive_controller/state",
        "piezo_plant/ground_truth", "/diagnostics")


def test_schema_rejects_a_repeated_topic():
    with pytest.raises(ValueError, match="topics=.*must not repeat a topic"):
        recording_schema.RECORDER.validate({"topics": ["position", "position"]})


def test_default_output_is_the_ros2_bag_record_name():
    import datetime
    assert recording_schema.default_output(datetime.datetime(2024, 5, 6, 7, 8, 9)) == \
        "rosbag2_2024_05_06-07_08_09"


# --- the recording thread's bookkeeping (fake subscriptions, no graph) ---------------------------

class _FakeQueue:
    """``take()`` of a subscription queue: (cdr, received_ns, publication_sequence_number)."""

    def __init__(self, messages):
        self.messages = list(messages)

    def __call__(self):
        if not self.messages:
            return None
        data, received, seq = self.messages.pop(0)
        return data, {"received_timestamp": received, "publication_sequence_number": seq}


class _FakeSink:
    def __init__(self):
        self.items = []

    def write(self, items):
        self.items += items


class _Conn:
    def __init__(self, topic):
        self.topic = topic


def _clock_cdr(t_ns):
    import struct
    return b"\x00\x01\x00\x00" + struct.pack("<iI", *divmod(t_ns, 10**9))


def _inbox(use_sim_time, *entries):
    sink = _FakeSink()
    inbox = recording_inbox.Inbox(sink, poll_period=60.0, use_sim_time=use_sim_time)
    inbox.stop()   # these tests call poll_once themselves
    for e in entries:
        inbox.add(e)
    return inbox, sink


def test_clock_ns_reads_a_serialised_clock():
    # sec = 3, nanosec = 5 -> 3 * 1e9 + 5 ns
    assert recording_inbox.clock_ns(_clock_cdr(3_000_000_005)) == 3_000_000_005


def test_sim_time_stamp_is_the_last_clock_received_before_the_message():
    # /clock 0.4 ms received at 100, 0.8 ms at 300 (wall ns); samples received at 200 and 350:
    # stamped 0.4 ms and 0.8 ms, in reception order though taken topic by topic
    pos = recording_inbox.Entry(_FakeQueue([(b"a", 200, 1), (b"b", 350, 2)]), _Conn("/p"), "/p")
    clock = recording_inbox.Entry(_FakeQueue([(_clock_cdr(400_000), 100, 1),
                                      (_clock_cdr(800_000), 300, 2)]),
                            None, "/clock", is_clock=True, track=False)
    inbox, sink = _inbox(True, pos, clock)
    assert inbox.poll_once() == 2
    assert [(c.topic, t, d) for c, t, d, _ in sink.items] == [("/p", 400_000, b"a"),
                                                            ("/p", 800_000, b"b")]


def test_real_time_stamp_is_the_reception_time_and_never_decreases():
    # received at 500 (first batch), then one received at 400 taken in the next batch: 500 again
    pos = recording_inbox.Entry(_FakeQueue([(b"a", 500, 1)]), _Conn("/p"), "/p")
    inbox, sink = _inbox(False, pos)
    inbox.poll_once()
    pos.take.messages.append((b"b", 400, 2))
    inbox.poll_once()
    assert [t for _, t, _, _ in sink.items] == [500, 500]


def test_a_gap_in_the_publication_sequence_counts_as_lost():
    # sequence 1, 2, 5: samples 3 and 4 never arrived -> 2 lost
    pos = recording_inbox.Entry(_FakeQueue([(b"a", 1, 1), (b"b", 2, 2), (b"c", 3, 5)]), _Conn("/p"),
                          "/p")
    inbox, _ = _inbox(False, pos)
    inbox.poll_once()
    assert inbox.lost == 2


def test_a_second_writers_numbers_are_no_gap():
    # writer A: 1, 2, 3; a second writer B (not yet seen by discovery) sends 50, then A 4: the
    # jump to 50 was B's numbering, not 46 lost messages; the entry stops tracking
    seqs = [1, 2, 3, 50, 4, 51]
    pos = recording_inbox.Entry(_FakeQueue([(b"m", k + 1, s) for k, s in enumerate(seqs)]),
                                _Conn("/diagnostics"), "/diagnostics")
    inbox, _ = _inbox(False, pos)
    inbox.poll_once()
    assert inbox.lost == 0 and not pos.track
    # one writer with a gap that the next message confirms: 1, 2, 5, 6 -> 2 lost
    pos = recording_inbox.Entry(_FakeQueue([(b"m", k + 1, s) for k, s in enumerate([1, 2, 5, 6])]),
                                _Conn("/p"), "/p")
    inbox, _ = _inbox(False, pos)
    inbox.poll_once()
    assert inbox.lost == 2 and pos.track


def test_the_lost_messages_are_named_by_topic():
    from types import SimpleNamespace
    entries = (SimpleNamespace(topic="/position", lost=0, pending=0),
               SimpleNamespace(topic="/voltage", lost=2, pending=0),
               SimpleNamespace(topic="/x/state", lost=0, pending=1))
    fake = SimpleNamespace(inbox=SimpleNamespace(entries=entries))
    assert recorder.RecorderNode._lost_by_topic(fake) == "/voltage 2, /x/state 1"
