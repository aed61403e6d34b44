"""One definition of time shared by the in-process loop and the ROS graph.

ROS stamps are integer nanoseconds; every conversion between a stamp, a sample index and the
float seconds the controller sees goes through these functions, so the in-process loop and
the lockstep graph hand the controller the same floats and agree bit for bit. No ROS import.
"""


def seconds(t_ns: int) -> float:
    """Seconds of an integer-nanosecond instant (the single conversion used everywhere)."""
    return t_ns * 1e-9


def period_ns(fs: float) -> int:
    """Sample period in integer nanoseconds for a sample rate ``fs`` in Hz (2.5 kHz -> 400000)."""
    if not fs > 0.0:
        raise ValueError(f"fs={fs!r}: must be > 0")
    return int(round(1e9 / fs))


def to_ns(t_s: float) -> int:
    """Integer nanoseconds of a duration in seconds (a timeout parameter)."""
    return int(round(t_s * 1e9))


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (sec, nanosec) pair."""
    return int(sec) * 1_000_000_000 + int(nanosec)


def ns_to_stamp(t_ns: int) -> tuple:
    """(sec, nanosec) of an integer-nanosecond instant, for filling a ROS header."""
    return divmod(int(t_ns), 1_000_000_000)


def stamp_ns(stamp) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (rclpy's or a rosbags message)."""
    return stamp_to_ns(stamp.sec, stamp.nanosec)


def set_stamp(stamp, t_ns: int) -> None:
    """Fill a ``builtin_interfaces/Time`` from integer nanoseconds."""
    stamp.sec, stamp.nanosec = ns_to_stamp(t_ns)


def lead_stamps(t_ns: int, last_ns: int | None, next_ns: int | None, period: int,
                lead: int, batch: int = 1) -> tuple:
    """The points a publisher sending ``lead`` samples ahead of a clock, ``batch`` points per
    message, owes at the tick ``t_ns``: ``(stamps, next_ns)``, ``next_ns`` being the first stamp
    not yet sent (``None`` before the first tick; ``last_ns`` the previous tick). The stamps of
    one tick go out in one message.

    On a tick of the ``period`` grid the points out so far continue: the points up to
    ``t + lead * period`` not yet sent, once there are ``batch`` of them (``lead = 0``,
    ``batch = 1``: the tick's own; ``batch = 1``: the one new point ``t + lead * period``). The
    first tick, a repeated or earlier one (a resent sample: a late reader may have missed the
    points), one beyond the points out or one off the grid sends its own point and the ``lead``
    after it. So after any tick the points up to ``t + (lead - batch + 1) * period`` at least
    are out (``batch <= lead + 1``: at least the tick's own).
    """
    if not 1 <= batch <= lead + 1:
        raise ValueError(f"batch={batch!r}: must be 1 .. lead + 1 = {lead + 1}")
    end = t_ns + lead * period
    if (next_ns is None or last_ns is None or t_ns <= last_ns or t_ns >= next_ns
            or (next_ns - t_ns) % period):
        next_ns = t_ns
    elif (end - next_ns) // period + 1 < batch:
        return [], next_ns
    stamps = list(range(next_ns, end + 1, period))
    return stamps, (stamps[-1] + period if stamps else next_ns)


def lead_points_out(ticks: int, lead: int, batch: int = 1) -> tuple:
    """``(messages, points)`` a :func:`lead_stamps` publisher has sent after ``ticks`` ticks of
    the grid from its first (resent ticks send no new point): the first tick ``lead + 1``
    points, then ``batch`` every ``batch`` ticks. A lockstep run of ``steps`` samples ends with
    ``points - steps`` points for samples that never come."""
    if ticks <= 0:
        return 0, 0
    batches = (ticks - 1) // batch
    return 1 + batches, lead + 1 + batch * batches
