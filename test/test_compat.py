"""rclpy's private API, used only through ``piezo_control.ros.compat``: each function works
with a real node or subscription of the installed rclpy, and fails loudly (``CompatError``,
never an ``AttributeError`` deep in a node, never a silent no-op) on an object that lacks what
it relies on, which is what an rclpy that changed under it would give."""

import time
import types

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.context import Context  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from piezo_control.ros import compat  # noqa: E402
from piezo_control.ros.compat import CompatError  # noqa: E402


@pytest.fixture
def context(ros_domain):
    ctx = Context()
    rclpy.init(args=["prog", "--ros-args", "-p", "gain:=2.5", "-p", "name:=x"], context=ctx,
               domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def node(context):
    n = rclpy.create_node("compat_probe", context=context)
    yield n
    n.destroy_node()


def test_parameter_overrides_are_what_rcl_gives_the_node(node):
    overrides = compat.parameter_overrides(node)
    assert {k: p.value for k, p in overrides.items() if k in ("gain", "name")} == \
        {"gain": 2.5, "name": "x"}
    assert all(isinstance(p, rclpy.parameter.Parameter) for p in overrides.values())


@pytest.mark.parametrize("stand_in", [types.SimpleNamespace(),
                                      types.SimpleNamespace(_parameter_overrides=[1, 2])],
                         ids=["missing", "not-a-mapping"])
def test_parameter_overrides_fails_loudly_without_the_private_dict(stand_in):
    with pytest.raises(CompatError, match="_parameter_overrides"):
        compat.parameter_overrides(stand_in)


def _clock_subscriptions(node):
    return [s for s in node.subscriptions if s.topic_name == "/clock"]


def test_detach_time_source_leaves_the_clock_to_the_caller(node):
    from rclpy.parameter import Parameter
    from rclpy.time import Time
    node.set_parameters([Parameter("use_sim_time", value=True)])
    assert len(_clock_subscriptions(node)) == 1          # rclpy's time source follows /clock
    compat.detach_time_source(node)
    assert _clock_subscriptions(node) == []              # ... and no longer does
    clock = node.get_clock()
    clock.set_ros_time_override(Time(nanoseconds=1234, clock_type=clock.clock_type))
    assert clock.now().nanoseconds == 1234
    # a later use_sim_time change no longer reaches a time source: no subscription comes back
    node.set_parameters([Parameter("use_sim_time", value=False)])
    node.set_parameters([Parameter("use_sim_time", value=True)])
    assert _clock_subscriptions(node) == []


@pytest.mark.parametrize("stand_in", [types.SimpleNamespace(),
                                      types.SimpleNamespace(_time_source=object())],
                         ids=["missing", "no-detach_node"])
def test_detach_time_source_fails_loudly_without_the_time_source(stand_in):
    with pytest.raises(CompatError, match="_time_source"):
        compat.detach_time_source(stand_in)


def test_take_serialized_takes_a_raw_message_without_an_executor(node):
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
    from rclpy.serialization import deserialize_message
    qos = QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    sub = node.create_subscription(Float64, "compat_topic", lambda _m: None, qos, raw=True)
    pub = node.create_publisher(Float64, "compat_topic", qos)
    assert compat.take_serialized(sub) is None            # empty queue: None, no blocking
    pub.publish(Float64(data=0.25))
    end = time.monotonic() + 20.0
    got = None
    while got is None and time.monotonic() < end:
        got = compat.take_serialized(sub)
        time.sleep(0.01)
    assert got is not None, "the published message never reached the subscription"
    raw, info = got
    assert isinstance(raw, bytes) and deserialize_message(raw, Float64).data == 0.25
    assert "source_timestamp" in info and "received_timestamp" in info
    node.destroy_publisher(pub)
    node.destroy_subscription(sub)


@pytest.mark.parametrize("stand_in", [
    types.SimpleNamespace(msg_type=Float64),
    types.SimpleNamespace(msg_type=Float64, handle=object()),
    types.SimpleNamespace(msg_type=Float64, handle=types.SimpleNamespace(take_message=print)),
], ids=["no-handle", "no-take_message", "handle-not-a-context-manager"])
def test_take_serialized_fails_loudly_without_the_handle(stand_in):
    with pytest.raises(CompatError, match="take_message"):
        compat.take_serialized(stand_in)
