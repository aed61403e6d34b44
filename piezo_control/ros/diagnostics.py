"""Health reporting of the nodes: :class:`Diagnostics` publishes a node's status on
``/diagnostics`` on a steady timer; :class:`Rejects` counts ignored inputs by reason and warns
with rclpy's log throttling; :func:`guarded` keeps an exception of a callback out of the
executor; :class:`RateMeter` and :class:`LatencyHistogram` are the statistics they report;
:func:`merge_summary` joins two conditions into one status as diagnostic_updater does.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Callable, Mapping

import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import ExternalShutdownException

from piezo_control.ros.clock import steady_clock

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR


class Rejects:
    """Counts ignored inputs by reason and warns at most once per ``period`` (wall) per reason."""

    def __init__(self, node, what: str, period: float = 1.0):
        self._name = node.get_logger().name
        self._loggers: dict = {}   # reason -> a logger of its own: its own throttle state
        self.what = what
        self.period = period
        self.counts: dict = {}
        self.total = 0

    def __call__(self, reason: str, detail: str = "") -> None:
        self.total += 1
        n = self.counts.get(reason, 0) + 1
        self.counts[reason] = n
        log = self._loggers.get(reason)
        if log is None:
            log = self._loggers[reason] = rclpy.logging.get_logger(self._name)
        log.warning(f"{self.what} ignored: {reason}{': ' + detail if detail else ''} "
                    f"({n} so far)", throttle_duration_sec=self.period)


def log_at(logger, level: str, text: str) -> None:
    """``logger.<level>(text)`` for a level known only at run time: rclpy keys a log call by
    its call site and refuses a second severity from the same one, so each has its own line."""
    if level == "error":
        logger.error(text)
    elif level == "warning":
        logger.warning(text)
    elif level == "info":
        logger.info(text)
    else:
        logger.debug(text)


def guarded(node, fn: Callable, on_error: Callable | None = None) -> Callable:
    """Wrap a callback so an unexpected exception is logged (throttled) and counted, never
    raised into the executor. ``node.callback_errors`` counts them. The wrapper then returns
    ``on_error(text, *args)`` (``text``: the logged line), or None."""
    if not hasattr(node, "callback_errors"):
        node.callback_errors = 0
    log = rclpy.logging.get_logger(node.get_logger().name)   # this callback's throttle state

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as exc:
            node.callback_errors += 1
            text = (f"{getattr(fn, '__name__', 'callback')} failed ({node.callback_errors} so "
                    f"far): {type(exc).__name__}: {exc}")
            log.error(text, throttle_duration_sec=1.0)
            return None if on_error is None else on_error(text, *args)
    return wrapper


def guarded_service(node, fn: Callable) -> Callable:
    """:func:`guarded` for a service whose response has ``success`` and ``message`` (Trigger,
    SetBool): the caller of a callback that failed still gets an answer, ``success = False``
    with the error, instead of waiting for one that never comes."""
    def answer(text, _request, response):
        response.success = False
        response.message = text
        return response
    return guarded(node, fn, answer)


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


def merge_summary(level, message: str, other_level, other: str) -> tuple:
    """``(level, message)`` with another condition merged in, as diagnostic_updater's
    ``DiagnosticStatusWrapper::mergeSummary`` does: the higher level; the messages joined
    with "; " when both are OK or both are not, the non-OK one's alone otherwise. Levels are
    ``DiagnosticStatus`` constants (bytes) or ints; the result has ``level``'s type."""
    a, b = _level(level), _level(other_level)
    if (b > 0) == (a > 0):
        if other:
            message = f"{message}; {other}" if message else other
    elif b > a:
        message = other
    n = max(a, b)
    return (bytes((n,)) if isinstance(level, bytes) else n), message


def _level(v) -> int:
    return v[0] if isinstance(v, bytes) else int(v)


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
