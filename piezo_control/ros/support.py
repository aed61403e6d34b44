"""The rclpy glue every node of the package shares: parameters from a Schema, QoS, diagnostics,
bad-input accounting and the ``main`` of an executable.

A node declares its parameters from its :class:`~piezo_control.core.params.Schema` (the single source
of truth) with :class:`SchemaParameters`:

* each parameter gets a ``ParameterDescriptor`` (type, description with unit and rule,
  ``FloatingPointRange``/``IntegerRange`` when both bounds are finite and inclusive, read-only);
* the start values (``--params-file``, ``-p``) are checked by the schema, an integer given for a
  float parameter (``-p k_p:=5000``) is taken as a float; an invalid value raises
  :class:`StartupError`, which :func:`main` turns into the one line
  ``<node>: invalid parameter <name>=<value>: <rule>`` on stderr and exit code 2 (no traceback);
  arguments rcl cannot parse (a params file that is missing or not YAML, a malformed ``-p``)
  give ``<node>: invalid arguments: <rcl's reason>``, exit code 2;
* rcl merges several params files by type, not by order: a value given with another type than
  in an earlier file (``k_p: 6000.5`` after ``k_p: 5000``, ``k_p: "fast"`` after ``k_p: 5000.0``)
  is dropped silently and the earlier one kept. The files are therefore read here too
  (:func:`params_file_values`): a value they give that the schema refuses, or that rcl did not
  deliver, is a start-up error as well (``-p`` values are not affected: they replace);
* an on-set callback looks only at this schema's parameters (``use_sim_time`` and unknown names
  are never its business), validates the full candidate set with ``Schema.validate`` and refuses
  with the reason, the old value kept; a post-set callback hands the accepted change to the node.
  An arithmetic error of the core object on values its rules let pass (an overflow, a division
  by an underflowed square) is a refusal too: ``<name>=<value>: cannot be evaluated: ...``
  (at start: ``invalid parameters: they cannot be evaluated together (...)``, exit code 2).

QoS (:func:`loop_qos`): the loop topics (``position``, ``voltage``, ``setpoint``) default to
RELIABLE + KEEP_LAST 1 + VOLATILE. Depth 1: a controller wants the newest sample, never a backlog.
Reliable: in lockstep exactly one message per topic is in flight, and reliability makes sure it
arrives; a reliable writer also serves every reader (a default-QoS subscriber, ``ros2 topic echo``,
``ros2 bag record``), while a best-effort writer would not match a reliable reader. Volatile:
a late joiner must not act on a stale sample. ``qos_reliability: best_effort`` is available for
a lossy link where a late sample is worth less than the next one. The observation topics
(``~/state``, ``~/ground_truth``) use :data:`OBSERVE_DEPTH`-deep reliable history (at least
``qos_depth``) so a recorder that lags a little loses nothing; they are not on the control path.

In lockstep (sim time) the *writers* of all these topics are TRANSIENT_LOCAL, readers of the
loop stay VOLATILE (so a bag replay or any volatile publisher still matches them). Discovery on
a loaded machine can lag by seconds, and an observer whose reader matched after the run started
would otherwise miss its first samples for good; with transient-local writers it receives the
last :data:`LOCKSTEP_HISTORY` samples (at least ``qos_depth``), none older than
:data:`LOCKSTEP_LIFESPAN_S` (QoS lifespan), on matching (the trajectory's
setpoints: that many points, in messages of ``points_per_message``); the graph runner asks
for transient-local, so it loses nothing unless its discovery lags by that many samples.
Volatile readers (the loop itself) never get history; ``ros2 topic echo``, which asks for
transient-local when every writer offers it, gets none older than the lifespan.

Executor (:func:`make_executor`): the ``EventsExecutor`` where it imports, else the
``SingleThreadedExecutor`` (``PIEZO_EXECUTOR=single`` forces it). Measured here (2 cores, other
load present): a 2.5 kHz timer had 1.2 % late ticks (interval > 1.5 periods) and used 0.29 s of
CPU per 3 s with the EventsExecutor, 8.4 % and 1.67 s with the SingleThreadedExecutor; the
lockstep graph ran 1100-1200 samples/s with it against 430-480 with the SingleThreadedExecutor
in every node. It is experimental in Jazzy, and it shows: its ``spin()`` does not return on
SIGINT/SIGTERM (Python never gets to run the signal handler), so :func:`spin` runs it in slices
of :data:`SPIN_SLICE_S` and checks a stop flag set by our own signal handlers between them; an
exception escaping a callback made it busy-loop forever, so every callback of our nodes is
wrapped by :func:`guarded`; and its teardown deadlocks now and then, so :func:`main` ends the
process without one (see there).
"""

from __future__ import annotations

import faulthandler
import functools
import math
import os
import re
import signal
import sys
import tempfile
import threading
import time
import traceback
from typing import Any, Callable, Mapping, Sequence

import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from piezo_control.core.params import Param, ParamError, Schema

__all__ = [
    "StartupError", "SchemaParameters", "descriptor_for", "loop_qos", "observe_qos",
    "OBSERVE_DEPTH", "Diagnostics", "OK", "WARN", "ERROR", "Rejects", "guarded",
    "LatencyHistogram", "SimClockFeed",
    "make_executor", "spin", "main", "steady_clock",
    "ros_arguments", "params_file_values",
]

# rclpy's own parameters (and its QoS-override namespace) are not ours to validate.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
ROS_OWN_PREFIXES = ("qos_overrides.",)

OBSERVE_DEPTH = 100        # ~/state, ~/ground_truth: 40 ms of backlog at 2.5 kHz
LOCKSTEP_HISTORY = 10000   # lockstep writers keep this many samples for late-matching observers
LOCKSTEP_LIFESPAN_S = 10.0   # ... for this long at most (wall time): no stale sample after that
SPIN_SLICE_S = 0.1         # how often the spin loop returns to Python (signals, rclpy.ok())
EXIT_GUARD_S = 1.5         # a teardown that takes longer than this ends the process anyway

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR


class StartupError(Exception):
    """A node cannot start; ``str()`` is the one line printed after ``<node>: ``."""


# --- time helpers ----------------------------------------------------------------------------

def steady_clock() -> Clock:
    """A steady (wall, monotonic) clock for timers that must run while sim time stands still."""
    return Clock(clock_type=ClockType.STEADY_TIME)


class SimClockFeed:
    """Set a ``use_sim_time`` node's clock from the ``/clock`` it already handles itself.

    rclpy's time source subscribes to ``/clock`` with a Python callback per message: in
    lockstep that is one more message taken and dispatched per step in every node, for a time
    the plant knows (it publishes ``/clock``) and the trajectory node receives on its own
    reliable subscription anyway. ``SimClockFeed(node)`` detaches the time source (the clock
    stays in ROS time) when ``use_sim_time`` is true and ``active`` (the node really is fed every
    ``/clock``); ``set(t_ns)`` moves the clock. Inactive (``set`` does nothing) otherwise, or
    when rclpy has no detachable time source.
    """

    def __init__(self, node, active: bool = True):
        self.clock = None
        ts = getattr(node, "_time_source", None)   # rclpy keeps it private; checked, not assumed
        if (active and bool(node.get_parameter("use_sim_time").value)
                and hasattr(ts, "detach_node")):
            ts.detach_node()
            self.clock = node.get_clock()
            from rclpy.time import Time
            self._time = Time

    @property
    def active(self) -> bool:
        """True when this feed, not rclpy's time source, moves the node clock."""
        return self.clock is not None

    def set(self, t_ns: int) -> None:
        if self.clock is not None:
            self.clock.set_ros_time_override(self._time(nanoseconds=t_ns))


# --- parameters ------------------------------------------------------------------------------

_ROS_TYPE = {
    "bool": ParameterType.PARAMETER_BOOL,
    "int": ParameterType.PARAMETER_INTEGER,
    "float": ParameterType.PARAMETER_DOUBLE,
    "str": ParameterType.PARAMETER_STRING,
    "float[]": ParameterType.PARAMETER_DOUBLE_ARRAY,
    "str[]": ParameterType.PARAMETER_STRING_ARRAY,
}


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


def descriptor_for(p: Param) -> ParameterDescriptor:
    """The ROS descriptor of one schema parameter (type, description, range, read-only)."""
    rule = p.rule()
    text = p.description
    if p.unit:
        text += f" [{p.unit}]"
    if rule:
        text += f"; rule: {rule}"
    d = ParameterDescriptor(description=text, type=_ROS_TYPE[p.kind], read_only=p.read_only)
    if rule:
        d.additional_constraints = rule
    # ROS ranges are closed intervals on scalars; open or half-infinite bounds stay in the text
    # (and in the on-set validation).
    if _finite(p.low) and _finite(p.high) and not p.low_open and not p.high_open:
        if p.kind == "float":
            d.floating_point_range = [FloatingPointRange(
                from_value=float(p.low), to_value=float(p.high), step=0.0)]
        elif p.kind == "int":
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    return d


def _ros_value(p: Param, value: Any) -> Any:
    """A normalised schema value as the Python value rclpy stores for the declared type."""
    if p.kind in ("float[]", "str[]"):
        return list(value)
    return value


def _from_ros(value: Any) -> Any:
    """A value received from rclpy (arrays arrive as ``array.array``) as plain Python."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return value.tolist()
    return value


class SchemaParameters:
    """Declares a schema's parameters on a node and keeps them validated.

    ``values`` is the current full, normalised set (tuples for arrays). ``apply(values,
    changed)`` is called after an accepted run-time change (``changed``: name -> new value).
    ``check(values)`` may add node-level rules (raise :class:`ParamError`); it runs at start and
    on every change. ``strict`` makes an override for a name the schema does not know (a typo in
    the YAML or ``-p``) a start-up error, as ``Schema.load_yaml`` does for the in-process runner.
    """

    def __init__(self, node, schema: Schema,
                 apply: Callable[[dict, dict], None] | None = None,
                 check: Callable[[dict], None] | None = None, strict: bool = True):
        self.node = node
        self.schema = schema
        self._apply = apply
        self._check = check
        self._pending: dict | None = None
        self.values = self._declare(strict)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    # -- start ------------------------------------------------------------------------------
    def _declare(self, strict: bool) -> dict:
        node = self.node
        overrides = getattr(node, "_parameter_overrides", {}) or {}
        if strict:
            for name in overrides:
                if (name in self.schema or name in ROS_OWN_PARAMETERS
                        or name.startswith(ROS_OWN_PREFIXES)):
                    continue
                exc = ParamError(name, _from_ros(overrides[name].value),
                                 "unknown parameter of this node")
                raise StartupError(f"invalid parameter {exc}")
        self._check_params_files(overrides)
        start = {}
        for p in self.schema:
            value = p.default
            if p.name in overrides:
                value = _from_ros(overrides[p.name].value)
            try:
                start[p.name] = p.check(value)   # an int for a float is taken as a float here
            except ParamError as exc:
                raise StartupError(f"invalid parameter {exc}") from None
        try:
            values = self.schema.validate(start)
            if self._check is not None:
                self._check(values)
        except ParamError as exc:
            raise StartupError(f"invalid parameter {exc}") from None
        except ArithmeticError as exc:   # the core overflowed on values its rules let pass
            raise StartupError(f"invalid parameters: they cannot be evaluated together "
                               f"({type(exc).__name__}: {exc})") from None
        for p in self.schema:
            try:
                node.declare_parameter(p.name, _ros_value(p, values[p.name]), descriptor_for(p),
                                       ignore_override=True)
            except Exception as exc:  # pragma: no cover - rclpy refusing a value we accepted
                raise StartupError(f"invalid parameter {p.name}={values[p.name]!r}: "
                                   f"{type(exc).__name__}: {exc}") from None
        return values

    def _check_params_files(self, overrides: Mapping) -> None:
        """What the params files give must be valid and must be what rcl delivered (see the
        module docstring: rcl drops a value of another type than an earlier file's)."""
        files, command_line = ros_arguments(_LAUNCH_ARGS)
        if not files:
            return
        node = self.node
        given = params_file_values(files, node.get_fully_qualified_name())
        for name, value in given.items():
            p = self.schema.by_name.get(name)
            if p is None or name in command_line:
                continue   # unknown names are refused above; -p replaces whatever the files say
            value = _yaml_number(p, value)
            try:
                want = p.check(value)
            except ParamError as exc:
                raise StartupError(f"invalid parameter {exc}") from None
            if name not in overrides:
                continue
            try:
                got = p.check(_from_ros(overrides[name].value))
            except ParamError:
                continue   # refused below, with the value rcl delivered
            if got != want:
                shown = list(got) if isinstance(got, tuple) else got
                raise StartupError(
                    f"invalid parameter {name}={value!r}: given with another type than in an "
                    f"earlier params file, whose {shown!r} rcl keeps instead; write it as a "
                    f"{p.kind} in every file")

    # -- run time ---------------------------------------------------------------------------
    def _candidate(self, parameters: Sequence[Parameter]) -> dict | None:
        mine = [p for p in parameters if p.name in self.schema]
        if not mine:
            return None
        candidate = dict(self.values)
        for p in mine:
            if p.type_ == Parameter.Type.NOT_SET:
                raise ParamError(p.name, None, "cannot be undeclared")
            candidate[p.name] = _from_ros(p.value)
        try:
            values = self.schema.validate(candidate)
            if self._check is not None:
                self._check(values)
        except ArithmeticError as exc:   # the core overflowed on values its rules let pass
            name, value = ((mine[0].name, _from_ros(mine[0].value)) if len(mine) == 1
                           else ("(parameters)", None))
            raise ParamError(name, value,
                             f"cannot be evaluated: {type(exc).__name__}: {exc}") from None
        return values

    def _on_set(self, parameters: list) -> SetParametersResult:
        try:
            values = self._candidate(parameters)
        except ParamError as exc:
            self.node.get_logger().warning(f"refused: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # a bug in a check must refuse, not crash the node
            return SetParametersResult(successful=False, reason=f"{type(exc).__name__}: {exc}")
        self._pending = values
        return SetParametersResult(successful=True)

    def _post_set(self, parameters: list) -> None:
        values, self._pending = self._pending, None
        if values is None:
            return
        changed = {k: v for k, v in values.items() if v != self.values.get(k)}
        self.values = values
        if changed and self._apply is not None:
            try:
                self._apply(values, changed)
            except Exception as exc:
                self.node.get_logger().error(
                    f"accepted {sorted(changed)} but could not apply it: "
                    f"{type(exc).__name__}: {exc}")


_LAUNCH_ARGS: Sequence[str] | None = None   # the arguments main() initialised rclpy with


def ros_arguments(argv: Sequence[str] | None) -> tuple:
    """``(params files, names given with -p)`` of a command line (``sys.argv`` if None)."""
    argv = sys.argv if argv is None else argv
    files: list = []
    names: set = set()
    inside = False
    it = iter(argv)
    for tok in it:
        if tok == "--ros-args":
            inside = True
        elif tok == "--":
            inside = False
        elif inside and tok == "--params-file":
            path = next(it, None)
            if path:
                files.append(path)
        elif inside and tok in ("-p", "--param"):
            rule = next(it, "")
            # name:=value, or node:name:=value (a rule for one node of a process)
            names.add(rule.split(":=", 1)[0].rsplit(":", 1)[-1])
    return files, names


def _node_key_matches(key: str, fqn: str) -> bool:
    """rcl's matching of a params-file node key (``/**`` any number of tokens, ``/*`` one, a
    leading ``/`` implied) against a fully qualified node name."""
    def match(pat, name):
        if not pat:
            return not name
        if pat[0] == "**":
            return any(match(pat[1:], name[i:]) for i in range(len(name) + 1))
        return bool(name) and pat[0] in ("*", name[0]) and match(pat[1:], name[1:])
    return match([t for t in key.split("/") if t], [t for t in fqn.split("/") if t])


def _walk_sections(doc, prefix: str = ""):
    """``(node key, ros__parameters mapping)`` of a params-file document (nested form too)."""
    if not isinstance(doc, Mapping):
        return
    for key, value in doc.items():
        if not isinstance(value, Mapping):
            continue
        path = f"{prefix}/{str(key).strip('/')}"
        if isinstance(value.get("ros__parameters"), Mapping):
            yield path, value["ros__parameters"]
        yield from _walk_sections({k: v for k, v in value.items() if k != "ros__parameters"},
                                  path)


def _flatten(params: Mapping, prefix: str = ""):
    for k, v in params.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            yield from _flatten(v, name + ".")
        else:
            yield name, v


def params_file_values(files: Sequence[str], fqn: str) -> dict:
    """Name -> value the params files give the node ``fqn``, read with PyYAML; later files
    (and later sections of a file) win, as the user means them to. A file PyYAML cannot read
    is skipped (rcl read it, or the start failed already)."""
    out: dict = {}
    for path in files:
        try:
            with open(path, encoding="utf-8") as fh:
                doc = yaml.safe_load(fh)
        except (OSError, yaml.YAMLError, UnicodeDecodeError):
            continue
        for key, params in _walk_sections(doc):
            if _node_key_matches(key, fqn):
                out.update(_flatten(params))
    return out


def _yaml_number(p: Param, value: Any) -> Any:
    """PyYAML reads ``1e-6`` (no dot) as a string where rcl reads a number: take it as one."""
    if isinstance(value, str) and p.kind in ("int", "float", "float[]"):
        try:
            return int(value) if p.kind == "int" else float(value)
        except ValueError:
            return value
    if isinstance(value, list) and p.kind == "float[]":
        return [_yaml_number(Param(p.name, 0.0, ""), v) for v in value]
    return value


# --- QoS -------------------------------------------------------------------------------------

def _durability(durable: bool):
    return DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE


def loop_qos(reliability: str = "reliable", depth: int = 1, durable: bool = False,
             samples_per_message: int = 1) -> QoSProfile:
    """Profile of the loop topics: KEEP_LAST ``depth``, reliable or best effort; VOLATILE, or
    TRANSIENT_LOCAL for a lockstep writer (``durable``, see the module docstring), whose history
    holds :data:`LOCKSTEP_HISTORY` samples: fewer messages when each carries
    ``samples_per_message`` (the trajectory's batches of points)."""
    rel = {"reliable": ReliabilityPolicy.RELIABLE,
           "best_effort": ReliabilityPolicy.BEST_EFFORT}[reliability]
    if durable:
        depth = max(int(depth), -(-LOCKSTEP_HISTORY // int(samples_per_message)))
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=rel,
                      durability=_durability(durable), lifespan=_lifespan(durable))


def observe_qos(depth: int = OBSERVE_DEPTH, durable: bool = False) -> QoSProfile:
    """Profile of the observation topics (``~/state``, ``~/ground_truth``)."""
    if durable:
        depth = max(int(depth), LOCKSTEP_HISTORY)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=ReliabilityPolicy.RELIABLE, durability=_durability(durable),
                      lifespan=_lifespan(durable))


def _lifespan(durable: bool) -> Duration:
    """A lockstep writer's samples expire after :data:`LOCKSTEP_LIFESPAN_S`; others never."""
    return Duration(seconds=LOCKSTEP_LIFESPAN_S) if durable else Duration()


def latched_qos() -> QoSProfile:
    """Reliable, transient-local, depth 1: a late subscriber still gets the last message."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


# --- bad input, callbacks --------------------------------------------------------------------

class Rejects:
    """Counts ignored inputs by reason and warns at most once per ``period`` (wall) per reason."""

    def __init__(self, node, what: str, period: float = 1.0):
        self._log = node.get_logger()
        self.what = what
        self.period = period
        self.counts: dict = {}
        self._last: dict = {}
        self.total = 0

    def __call__(self, reason: str, detail: str = "") -> None:
        self.total += 1
        n = self.counts.get(reason, 0) + 1
        self.counts[reason] = n
        now = time.monotonic()
        if now - self._last.get(reason, -math.inf) >= self.period:
            self._last[reason] = now
            self._log.warning(f"{self.what} ignored: {reason}{': ' + detail if detail else ''} "
                              f"({n} so far)")


def guarded(node, fn: Callable) -> Callable:
    """Wrap a callback so an unexpected exception is logged and counted, never raised into the
    executor (the EventsExecutor busy-loops after one). ``node.callback_errors`` counts them."""
    if not hasattr(node, "callback_errors"):
        node.callback_errors = 0

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if _STOP_HOOK:
            _STOP_HOOK[0]()      # a stop signal came while the executor kept dispatching
        try:
            return fn(*args, **kwargs)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as exc:
            node.callback_errors += 1
            if node.callback_errors <= 3 or node.callback_errors % 1000 == 0:
                node.get_logger().error(
                    f"{getattr(fn, '__name__', 'callback')} failed "
                    f"({node.callback_errors} so far): {type(exc).__name__}: {exc}")
            return None
    return wrapper


# --- diagnostics -----------------------------------------------------------------------------

class Diagnostics:
    """Publishes one ``DiagnosticStatus`` on ``/diagnostics`` every ``period`` (steady clock, so
    a stalled lockstep loop is still reported). ``report()`` returns ``(level, message,
    values)`` with ``values`` a mapping or a sequence of (key, value) pairs."""

    def __init__(self, node, period: float, hardware_id: str,
                 report: Callable[[], tuple], task: str = ""):
        self.node = node
        self.hardware_id = hardware_id
        self._report = report
        self.name = node.get_fully_qualified_name().lstrip("/") + (f": {task}" if task else "")
        self.pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.timer = node.create_timer(period, guarded(node, self.publish), clock=steady_clock())

    def publish(self) -> None:
        level, message, values = self._report()
        items = values.items() if isinstance(values, Mapping) else values
        st = DiagnosticStatus(level=level, name=self.name, message=message,
                              hardware_id=self.hardware_id,
                              values=[KeyValue(key=str(k), value=_fmt(v)) for k, v in items])
        msg = DiagnosticArray(status=[st])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class LatencyHistogram:
    """Latencies in 10 us bins up to 100 ms (and an overflow bin): percentiles over a whole
    run in constant memory and O(1) per sample."""

    BIN_NS = 10_000
    BINS = 10_000

    def __init__(self):
        self.counts = [0] * (self.BINS + 1)
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        self.counts[min(max(ns, 0) // self.BIN_NS, self.BINS)] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_us(self, q: float) -> float:
        """The upper edge of the bin holding the q-th percentile (us); nan when empty."""
        if self.n == 0:
            return math.nan
        want = q / 100.0 * self.n
        run = 0
        for i, c in enumerate(self.counts):
            run += c
            if run >= want and c:
                return (i + 1) * self.BIN_NS / 1000.0
        return math.inf


class RateMeter:
    """Achieved rate and late events between two diagnostics reports (wall time)."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.count = 0
        self.late = 0
        self.max_interval = 0.0
        self._prev = None
        self._win_count = 0
        self._win_start = time.monotonic()

    def tick(self) -> None:
        now = time.monotonic()
        if self._prev is not None:
            dt = now - self._prev
            if dt > 1.5 * self.period_s:
                self.late += 1
            if dt > self.max_interval:
                self.max_interval = dt
        self._prev = now
        self.count += 1
        self._win_count += 1

    def rate(self) -> float:
        """Events per second since the last call (resets the window)."""
        now = time.monotonic()
        dt = now - self._win_start
        r = self._win_count / dt if dt > 0 else 0.0
        self._win_start, self._win_count = now, 0
        return r


# --- executor, main --------------------------------------------------------------------------

def make_executor(context=None):
    """EventsExecutor where available (see the module docstring for the measured reason),
    else SingleThreadedExecutor; ``PIEZO_EXECUTOR=single`` or ``=events`` forces one."""
    choice = os.environ.get("PIEZO_EXECUTOR", "events").strip().lower()
    if choice != "single":
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except (ImportError, AttributeError):  # pragma: no cover - older rclpy
            pass
    return SingleThreadedExecutor(context=context)


def spin(executor, context=None, until: Callable[[], bool] | None = None) -> None:
    """Spin in slices so signals are handled and ``rclpy.ok()`` is checked (see docstring).
    Returns when the context shuts down or ``until()`` becomes true."""
    never = Future()
    while rclpy.ok(context=context) and not (until is not None and until()):
        executor.spin_until_future_complete(never, timeout_sec=SPIN_SLICE_S)


def main(node_factory: Callable[[], Any], node_name: str, args=None,
         hard_exit: bool = True) -> int:
    """Run one node (or the sequence of nodes ``node_factory`` returns, on one executor: see
    ``piezo_sim.nodes.composed``): init, build (a :class:`StartupError` -> one line on stderr, exit
    2), spin until SIGINT/SIGTERM, then end the process with code 0. Arguments rcl cannot parse: one
    line, exit 2. Any other exception while building or spinning is a bug: its traceback,
    exit code 1.

    Signals are ours, not rclpy's: its handlers raise ``KeyboardInterrupt`` wherever Python
    happens to be, often inside a callback at 2.5 kHz; our handler only sets a flag, which the
    spin loop sees within :data:`SPIN_SLICE_S`.

    Teardown. With the SingleThreadedExecutor: ``node.destroy_node()``, ``rclpy.try_shutdown()``.
    With the EventsExecutor (experimental in Jazzy) every teardown step was seen to deadlock on a
    loaded machine -- ``executor.shutdown()``, ``destroy_node()``, ``try_shutdown()`` (logging
    fini) and the executor's own destructor, about once in fifty exits, the main thread holding
    the GIL while an executor thread waits for it -- so once the spin loop has ended the process
    is ended with ``os._exit`` (after flushing stdout/stderr), with no teardown: DDS peers drop
    the node when its lease expires. Its spin slice does not end while events keep coming (a
    2.5 kHz timer on a starved machine held it for 3 s after SIGINT), so after a signal the next
    callback (:func:`guarded`) ends the process at its start instead. ``hard_exit=False`` (in-process use) tears down and returns
    the code instead; a guard thread still ends the process after :data:`EXIT_GUARD_S` if that
    hangs.
    """
    global _LAUNCH_ARGS
    _LAUNCH_ARGS = args
    try:
        _init_quietly(args)
    except Exception as exc:  # RCLError: a params file or a -p rule rcl cannot parse
        print(f"{node_name}: invalid arguments: {_rcl_reason(exc)}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        if hard_exit:
            os._exit(2)
        return 2
    stop = threading.Event()
    nodes: list = []
    executor = None

    def on_signal(signum, frame):
        stop.set()
        if isinstance(executor, SingleThreadedExecutor) or not hard_exit:
            return
        # The EventsExecutor does not end a spin slice while events keep coming (a 2.5 kHz
        # timer on a starved machine kept it in one for seconds): the next callback ends the
        # process instead, at a callback boundary, as the spin loop would have.
        _STOP_HOOK[:] = [lambda: _end_process(nodes, node_name, 0)]

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # kill -USR1: stacks to stderr
    code = 0
    try:
        try:
            built = node_factory()
            nodes = list(built) if isinstance(built, (list, tuple)) else [built]
        except StartupError as exc:
            print(f"{node_name}: {exc}", file=sys.stderr, flush=True)
            code = 2
        if nodes and not stop.is_set():
            executor = make_executor()
            _KEEP.append(executor)   # never freed before the process ends (see above)
            for node in nodes:
                executor.add_node(node)
            spin(executor, until=stop.is_set)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # a bug (not a bad parameter): its traceback, never a silent exit 0
        traceback.print_exc()
        sys.stderr.flush()
        code = 1
    finally:
        _STOP_HOOK.clear()
        events = executor is not None and not isinstance(executor, SingleThreadedExecutor)
        if hard_exit and (events or not nodes):
            _end_process(nodes, node_name, code)
        _print_exit_report(nodes, node_name)
        guard = threading.Timer(EXIT_GUARD_S, _exit_now, args=(node_name, code))
        guard.daemon = True
        guard.start()
        for node in nodes:
            if executor is not None:
                try:
                    executor.remove_node(node)
                except Exception:  # pragma: no cover
                    pass
            node.destroy_node()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
        guard.cancel()
    sys.stdout.flush()
    sys.stderr.flush()
    if hard_exit:
        os._exit(code)
    return code


_KEEP: list = []   # executors of main(): alive until the process ends
_STOP_HOOK: list = []   # [callable] once a stop signal came (see main's on_signal)


def _print_exit_report(nodes: Sequence, node_name: str) -> None:
    """Each node's exit report, under its own name when the process runs several."""
    for node in nodes:
        try:   # plain stderr: the logger may need the context, and this is the last word
            report = getattr(node, "exit_report", None)
            text = report() if report is not None else None
            if text:
                name = node_name if len(nodes) == 1 else node.get_name()
                print(f"[INFO] [{name}]: {text}", file=sys.stderr, flush=True)
        except Exception:  # pragma: no cover - never block the exit
            pass


def _end_process(nodes: Sequence, node_name: str, code: int) -> None:
    """The EventsExecutor's end (see :func:`main`): the exit reports, flush, ``os._exit``."""
    _print_exit_report(nodes, node_name)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _init_quietly(args) -> None:
    """``rclpy.init`` with what rcl writes to stderr held back: on arguments it cannot parse
    it logs a line of its own ("Failed to parse global arguments") before raising, and the
    caller prints the one line instead. Whatever it writes on a successful init is passed on."""
    sys.stderr.flush()
    saved = os.dup(2)
    ok = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                text = held.read()
                if text:
                    os.write(2, text)


def _rcl_reason(exc: Exception) -> str:
    """rcl's message without its prefix and source locations (``, at /path/file.c:123``)."""
    text = str(exc).strip().removeprefix("failed to initialize rcl: ")
    return re.sub(r", at [^,]*:\d+", "", text).strip() or type(exc).__name__


def _exit_now(node_name: str, code: int) -> None:
    print(f"[WARN] [{node_name}]: shutdown did not finish in {EXIT_GUARD_S:g} s: exiting",
          file=sys.stderr, flush=True)
    os._exit(code)
