"""Desired motion trajectory x_d(t): quintic polynomial segments joined by dwells.

The paper's Fig. 3 trajectory is made of quintic segments, and its stability argument needs
x_d twice continuously differentiable with bounded derivatives; segments that share position,
velocity and acceleration at every joint give that by construction. ``Trajectory`` is built
and validated by ``from_waypoints`` (a bad argument is a ``ParamError`` naming it) and sampled
per tick by ``sample``/``is_moving``: plain Python floats with a cached current piece, so the
common monotone-time case costs two comparisons. No rclpy, no numpy.
"""

from __future__ import annotations

import math
import numbers
from bisect import bisect_right
from dataclasses import dataclass, field

from piezo_control.core.rules import ParamError, nonnegative, positive, real
from piezo_control.core.timebase import seconds

__all__ = ["ParamError", "TrajectoryError", "QuinticSegment", "Trajectory", "DEFAULTS",
           "reference_at"]

# --- paper defaults (Fig. 3) -------------------------------------------------------------------
# Section VII: 30 µm range, peak velocity 1.1 mm/s, peak acceleration ≈0.07 m/s². A rest-to-rest
# quintic over h in T peaks at 1.875·h/T and 5.774·h/T² (= 10/√3·h/T²); h = 30 µm, T = 51 ms gives
# 1.103 mm/s and 0.0666 m/s². The 5 µm offset keeps the 0-45 µm strain-gauge sensor off its lower
# rail (a reading clipped at 0 would hide the error during the low dwells).
_PAPER_WAYPOINTS = (5e-6, 35e-6, 5e-6)      # m
_PAPER_MOVE_DURATIONS = (0.051, 0.051)      # s
_PAPER_DWELLS = (0.1, 0.2, 0.2)             # s  -> total 0.602 s

#: Paper defaults as plain lists (read by ``schemas.TRAJECTORY``). Velocities and accelerations
#: are written as floats so that a ROS parameter declared from them is a DOUBLE_ARRAY.
DEFAULTS = {
    "waypoints": list(_PAPER_WAYPOINTS),
    "move_durations": list(_PAPER_MOVE_DURATIONS),
    "dwells": list(_PAPER_DWELLS),
    "velocities": [0.0, 0.0, 0.0],
    "accelerations": [0.0, 0.0, 0.0],
    "cycles": 1,
}


#: the trajectory's errors are the core's one parameter-rule error (name kept for callers)
TrajectoryError = ParamError


# --- one quintic segment -----------------------------------------------------------------------

def quintic_coefficients(x0, v0, a0, x1, v1, a1, T) -> tuple:
    """``(c0, .., c5)`` of the quintic ``x(tau) = sum c_i tau^i`` on ``[0, T]`` that starts at
    ``(x0, v0, a0)`` and ends at ``(x1, v1, a1)`` (position, velocity, acceleration)."""
    h = x1 - x0
    T2 = T * T
    c3 = (20.0 * h - (8.0 * v1 + 12.0 * v0) * T - (3.0 * a0 - a1) * T2) / (2.0 * T2 * T)
    c4 = ((-30.0 * h + (14.0 * v1 + 16.0 * v0) * T + (3.0 * a0 - 2.0 * a1) * T2)
          / (2.0 * T2 * T2))
    c5 = (12.0 * h - 6.0 * (v1 + v0) * T + (a1 - a0) * T2) / (2.0 * T2 * T2 * T)
    return (x0, v0, 0.5 * a0, c3, c4, c5)


@dataclass(frozen=True)
class QuinticSegment:
    """x(τ) = c0 + c1 τ + … + c5 τ⁵, τ = t - t0 ∈ [0, duration], meeting (x0, v0, a0) at τ = 0
    and (x1, v1, a1) at τ = T (the six boundary conditions fix the six coefficients).

    Closed form (h = x1 - x0):
        c0 = x0, c1 = v0, c2 = a0/2,
        c3 = ( 20h - (8 v1 + 12 v0) T - (3 a0 -   a1) T²) / (2 T³)
        c4 = (-30h + (14 v1 + 16 v0) T + (3 a0 - 2 a1) T²) / (2 T⁴)
        c5 = ( 12h - 6 (v1 + v0) T     + (  a1 -   a0) T²) / (2 T⁵)
    Rest-to-rest (v, a = 0 at both ends) this is h·(10 s³ - 15 s⁴ + 6 s⁵), s = τ/T: monotone,
    peak velocity 1.875 h/T at s = 1/2, peak acceleration 10/√3 h/T² ≈ 5.774 h/T².
    """

    t0: float
    duration: float
    x0: float
    v0: float
    a0: float
    x1: float
    v1: float
    a1: float
    coefficients: tuple = field(init=False, repr=False, compare=False)  # (c0, …, c5)
    _horner: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for name in ("t0", "duration", "x0", "v0", "a0", "x1", "v1", "a1"):
            object.__setattr__(self, name, real(name, getattr(self, name)))
        T = self.duration
        if not T > 0.0:
            raise ParamError("duration", T, "must be > 0")
        x0, v0, a0, x1, v1, a1 = self.x0, self.v0, self.a0, self.x1, self.v1, self.a1
        # (a T whose T^5 underflows to 0 raises ZeroDivisionError: an ArithmeticError, which
        # the parameter layer refuses as "cannot be evaluated")
        c = quintic_coefficients(x0, v0, a0, x1, v1, a1, T)
        _, _, _, c3, c4, c5 = c
        # Horner coefficients of x, v = x', a = x'' in one flat tuple (unpacked in one go).
        horner = c + (v0, a0, 3.0 * c3, 4.0 * c4, 5.0 * c5, a0, 6.0 * c3, 12.0 * c4, 20.0 * c5)
        # Every Horner partial sum for tau in [0, T] is at most sum |c_i| max(1, T)^i: finite
        # (with a factor 2 to spare for rounding) means no sample can be inf or NaN.
        reach = max(1.0, T)
        for chain in (horner[0:6], horner[6:11], horner[11:15]):
            bound = 0.0
            for coef in reversed(chain):
                bound = abs(coef) + reach * bound
            if not math.isfinite(2.0 * bound):
                raise ParamError("duration", T, f"too short for the move {x0!r} -> {x1!r} "
                                 f"(v {v0!r} -> {v1!r}, a {a0!r} -> {a1!r}): its "
                                 "position, velocity or acceleration overflows")
        object.__setattr__(self, "coefficients", c)
        object.__setattr__(self, "_horner", horner)

    @property
    def t1(self) -> float:
        """End time t0 + duration."""
        return self.t0 + self.duration

    def sample(self, t):
        """(x, v, a) at time t. t is clamped to [t0, t0 + duration]; at the ends the boundary
        values are returned exactly (not the rounded polynomial)."""
        tau = t - self.t0
        if tau <= 0.0:
            return (self.x0, self.v0, self.a0)
        if tau >= self.duration:
            return (self.x1, self.v1, self.a1)
        return _horner(self._horner, tau)

    # -- analytic extrema (construction-time, not per sample) --

    def _acc_s(self, s):
        """a at normalised time s = τ/T."""
        return _horner(self._horner, s * self.duration)[2]

    def _jerk_roots(self):
        """Roots of the jerk 6c3 + 24c4 τ + 60c5 τ² inside (0, T), as normalised s, sorted."""
        _, _, _, c3, c4, c5 = self.coefficients
        T = self.duration
        # In s = τ/T every coefficient has units of jerk, so a relative degeneracy test is fair.
        return _quadratic_roots_in_unit(60.0 * c5 * T * T, 24.0 * c4 * T, 6.0 * c3)

    def _velocity_candidates(self):
        """Normalised times where |v| can peak: ends and the roots of a (at most one per
        interval between jerk roots, since a is monotone there; found by bisection)."""
        knots = [0.0] + self._jerk_roots() + [1.0]
        cand = [0.0, 1.0]
        for lo, hi in zip(knots[:-1], knots[1:]):
            flo, fhi = self._acc_s(lo), self._acc_s(hi)
            if flo == 0.0:
                cand.append(lo)
            if fhi == 0.0:
                cand.append(hi)
            if flo * fhi < 0.0:
                for _ in range(200):            # bisection: stops when the bracket stops shrinking
                    mid = 0.5 * (lo + hi)
                    if mid <= lo or mid >= hi:
                        break
                    fm = self._acc_s(mid)
                    if fm == 0.0:
                        lo = hi = mid
                        break
                    if (fm < 0.0) == (flo < 0.0):
                        lo, flo = mid, fm
                    else:
                        hi = mid
                cand.append(0.5 * (lo + hi))
        return cand

    def _peak(self, candidates, index):
        best_v, best_t = -1.0, self.t0
        h = self._horner
        T = self.duration
        for s in candidates:
            val = abs(_horner(h, s * T)[index])
            if val > best_v:
                best_v, best_t = val, self.t0 + s * T
        return best_v, best_t

    def peak_velocity(self) -> float:
        """max |v| over the segment (analytic: ends and the roots of a)."""
        return self._peak(self._velocity_candidates(), 1)[0]

    def peak_velocity_time(self) -> float:
        """Time at which |v| is largest (first such candidate)."""
        return self._peak(self._velocity_candidates(), 1)[1]

    def peak_acceleration(self) -> float:
        """max |a| over the segment (analytic: ends and the roots of the jerk)."""
        return self._peak([0.0, 1.0] + self._jerk_roots(), 2)[0]

    def peak_acceleration_time(self) -> float:
        """Time at which |a| is largest (first such candidate)."""
        return self._peak([0.0, 1.0] + self._jerk_roots(), 2)[1]


def _horner(h, tau):
    c0, c1, c2, c3, c4, c5, d1, d2, d3, d4, d5, e2, e3, e4, e5 = h
    return (c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5)))),
            d1 + tau * (d2 + tau * (d3 + tau * (d4 + tau * d5))),
            e2 + tau * (e3 + tau * (e4 + tau * e5)))


def _quadratic_roots_in_unit(A, B, C):
    """Real roots of A s² + B s + C strictly inside (0, 1), sorted (degenerate cases handled)."""
    scale = abs(A) + abs(B) + abs(C)
    if scale == 0.0:
        return []
    roots = []
    if abs(A) <= 1e-12 * scale:                 # effectively linear
        if abs(B) > 1e-12 * scale:
            roots = [-C / B]
    else:
        disc = B * B - 4.0 * A * C
        if disc >= 0.0:
            q = -0.5 * (B + math.copysign(math.sqrt(disc), B))   # stable form, no cancellation
            roots = [q / A]
            if q != 0.0:
                roots.append(C / q)
    return sorted(r for r in roots if 0.0 < r < 1.0)


# --- the trajectory ----------------------------------------------------------------------------

def _sequence(name, value):
    if (isinstance(value, (str, bytes)) or not hasattr(value, "__len__")
            or not hasattr(value, "__iter__")):
        raise ParamError(name, value, "must be a list or tuple of numbers")
    return list(value)


class Trajectory:
    """A C2 desired trajectory: dwells at waypoints and quintic moves between them, optionally
    repeated ``cycles`` times. Build it with :meth:`from_waypoints` or :meth:`paper`.

    Piece order of one cycle: dwell[0] at waypoint 0, move 0, dwell[1] at waypoint 1, …,
    move N-2, dwell[N-1] at waypoint N-1. Zero-length dwells are not pieces.
    """

    __slots__ = ("waypoints", "move_durations", "dwells", "velocities", "accelerations",
                 "cycles", "start_time", "end_time", "duration", "period",
                 "_pattern", "_offsets", "_cycle_segments", "_before", "_after", "_cycle",
                 "_cycle_bounds", "_cur")

    def __init__(self, waypoints, move_durations, dwells, velocities, accelerations, cycles,
                 start_time):
        """Internal: arguments already validated floats/tuples (use :meth:`from_waypoints`).

        Only one cycle is built: cycle c is the same pieces shifted by c·period, computed when
        a sample falls in it, so a trajectory of a million cycles costs what one costs."""
        self.waypoints = waypoints
        self.move_durations = move_durations
        self.dwells = dwells
        self.velocities = velocities
        self.accelerations = accelerations
        self.cycles = cycles
        self.start_time = start_time
        n = len(waypoints)

        # Offsets of piece boundaries within one cycle, accumulated once; cycle c starts at
        # start_time + (c·period + offset), so that rounding does not drift across cycles.
        pattern = []                              # (offset_start, offset_end, const, horner)
        segments = []
        off = 0.0
        for i in range(n):
            if dwells[i] > 0.0:
                pattern.append((off, off + dwells[i], (waypoints[i], 0.0, 0.0), None))
                off += dwells[i]
            if i < n - 1:
                try:
                    seg = QuinticSegment(start_time + off, move_durations[i], waypoints[i],
                                         velocities[i], accelerations[i], waypoints[i + 1],
                                         velocities[i + 1], accelerations[i + 1])
                except ParamError as exc:   # named as the parameter that sets it
                    raise ParamError("move_durations", move_durations[i], exc.rule,
                                     i) from None
                segments.append(seg)
                pattern.append((off, off + move_durations[i], None, seg._horner))
                off += move_durations[i]
        self.period = off
        self._pattern = tuple(pattern)
        self._offsets = tuple(p[0] for p in pattern)
        self._cycle_segments = tuple(segments)    # cycle 0's (the coefficients are in tau)
        end = start_time + ((cycles - 1) * off + pattern[-1][1])   # N >= 2: there is a move
        self.end_time = end
        self.duration = end - start_time
        self._before = (-math.inf, start_time, (waypoints[0], velocities[0], accelerations[0]),
                        None)
        self._after = (end, math.inf, (waypoints[-1], velocities[-1], accelerations[-1]), None)
        self._cycle = None                        # the cycle whose bounds are cached
        self._cycle_bounds = ()
        # The current piece as ONE tuple (start, end, constant-or-None, horner-or-None): it is
        # replaced atomically, so concurrent callers never see a start of one piece with the
        # coefficients of another.
        self._cur = self._before

    def _cycle_start(self, c: int) -> float:
        return self.start_time + (c * self.period + 0.0)

    @property
    def segments(self) -> tuple:
        """Every move of every cycle as a :class:`QuinticSegment` (built on request)."""
        out = []
        for c in range(self.cycles):
            base = c * self.period
            for seg, (o0, *_rest) in zip(self._cycle_segments,
                                         (p for p in self._pattern if p[3] is not None)):
                out.append(QuinticSegment(self.start_time + (base + o0), seg.duration,
                                          seg.x0, seg.v0, seg.a0, seg.x1, seg.v1, seg.a1))
        return tuple(out)

    # -- construction --

    @classmethod
    def from_waypoints(cls, waypoints, move_durations, dwells, velocities=None,
                       accelerations=None, cycles=1, start_time=0.0) -> "Trajectory":
        """Trajectory through ``waypoints`` (m, N >= 2).

        move_durations: N-1 values (s, > 0), move i goes waypoint i -> i+1.
        dwells: N values (s, >= 0); dwell[i] is held at waypoint i before the move leaving it,
            dwell[N-1] after the final move.
        velocities, accelerations: N values at the waypoints (default 0). A nonzero one needs
            dwell 0 at that waypoint (the stage cannot move while it dwells).
        cycles: >= 1 repetitions of the whole pattern; > 1 requires the last waypoint (and its
            velocity and acceleration) equal to the first, so the repeat joins C2.
        start_time: time (s) of the beginning of dwell[0].
        """
        wp = _sequence("waypoints", waypoints)
        if not wp:
            raise ParamError("waypoints", waypoints, "is empty, must have at least 2 entries")
        if len(wp) < 2:
            raise ParamError("waypoints", waypoints,
                             f"must have at least 2 entries, got {len(wp)}")
        n = len(wp)
        md = _sequence("move_durations", move_durations)
        dw = _sequence("dwells", dwells)
        vel = [0.0] * n if velocities is None else _sequence("velocities", velocities)
        acc = [0.0] * n if accelerations is None else _sequence("accelerations", accelerations)
        for name, seq, want, rule in (
                ("move_durations", md, n - 1, "len(waypoints) - 1"),
                ("dwells", dw, n, "len(waypoints)"),
                ("velocities", vel, n, "len(waypoints)"),
                ("accelerations", acc, n, "len(waypoints)")):
            if len(seq) != want:
                raise ParamError(name, list(seq),
                                 f"has {len(seq)} entries, must have {rule} = {want}")
        wp = tuple(real("waypoints", v, i) for i, v in enumerate(wp))
        md = tuple(real("move_durations", v, i) for i, v in enumerate(md))
        dw = tuple(real("dwells", v, i) for i, v in enumerate(dw))
        vel = tuple(real("velocities", v, i) for i, v in enumerate(vel))
        acc = tuple(real("accelerations", v, i) for i, v in enumerate(acc))
        for i, v in enumerate(md):
            positive("move_durations", v, i)
        for i, v in enumerate(dw):
            nonnegative("dwells", v, i)
        for name, seq in (("velocities", vel), ("accelerations", acc)):
            for i, v in enumerate(seq):
                if v != 0.0 and dw[i] > 0.0:
                    raise ParamError(name, v, f"must be 0 where dwells[{i}]={dw[i]!r} > 0 "
                                     "(the stage is at rest during a dwell)", i)
        if isinstance(cycles, bool) or not isinstance(cycles, numbers.Integral):
            raise ParamError("cycles", cycles, "must be an integer >= 1")
        cycles = int(cycles)
        if cycles < 1:
            raise ParamError("cycles", cycles, "must be >= 1")
        if cycles > 1:
            for name, seq in (("waypoints", wp), ("velocities", vel), ("accelerations", acc)):
                if seq[-1] != seq[0]:
                    raise ParamError("cycles", cycles,
                                     f"cycles > 1 needs {name}[-1]={seq[-1]!r} equal to "
                                     f"{name}[0]={seq[0]!r} (the repeat must join C2)")
        start_time = real("start_time", start_time)
        return cls(wp, md, dw, vel, acc, cycles, start_time)

    @classmethod
    def paper(cls) -> "Trajectory":
        """Fig. 3 of the paper: 5 -> 35 -> 5 µm, 51 ms rest-to-rest quintic moves, dwells
        0.1 / 0.2 / 0.2 s (0.602 s). Section VII reports a 30 µm range with peaks 1.1 mm/s and
        0.07 m/s²; a rest-to-rest quintic peaks at 1.875·h/T and 5.774·h/T², so h = 30 µm needs
        T ≈ 51 ms (1.103 mm/s, 0.0666 m/s²). The 5 µm offset keeps the 0-45 µm strain-gauge
        sensor off its lower rail."""
        return cls.from_waypoints(_PAPER_WAYPOINTS, _PAPER_MOVE_DURATIONS, _PAPER_DWELLS)

    # -- per-sample --

    def _seek(self, t):
        if t != t:
            raise ParamError("t", t, "must not be NaN")
        if t < self.start_time:
            cur = self._before
        elif t >= self.end_time:
            cur = self._after
        else:
            # the cycle: the last one whose start is <= t (the division only proposes it)
            c = min(max(int((t - self.start_time) // self.period), 0), self.cycles - 1)
            while c > 0 and self._cycle_start(c) > t:
                c -= 1
            while c + 1 < self.cycles and self._cycle_start(c + 1) <= t:
                c += 1
            if c != self._cycle:
                base = c * self.period
                self._cycle_bounds = tuple(self.start_time + (base + o) for o in self._offsets)
                self._cycle = c
            bounds = self._cycle_bounds
            j = bisect_right(bounds, t) - 1
            o0, o1, const, horner = self._pattern[j]
            base = c * self.period
            cur = (bounds[j], self.start_time + (base + o1), const, horner)
        self._cur = cur
        return cur

    def sample(self, t):
        """(x_d, ẋ_d, ẍ_d) at time t (s). Before the start: the first waypoint with its boundary
        velocity/acceleration; at and after the end: the last waypoint. NaN t raises."""
        a, b, k, h = self._cur
        if not (a <= t < b):                     # also true for NaN -> _seek raises
            a, b, k, h = self._seek(t)
        if k is not None:
            return k
        tau = t - a
        c0, c1, c2, c3, c4, c5, d1, d2, d3, d4, d5, e2, e3, e4, e5 = h
        return (c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5)))),
                d1 + tau * (d2 + tau * (d3 + tau * (d4 + tau * d5))),
                e2 + tau * (e3 + tau * (e4 + tau * e5)))

    def is_moving(self, t) -> bool:
        """True inside a move (half-open [start, end) of a "motion" window)."""
        cur = self._cur
        if not (cur[0] <= t < cur[1]):
            cur = self._seek(t)
        return cur[2] is None

    # -- summaries --

    def windows(self):
        """[(t_start, t_end, "motion"|"dwell"), …] in time order, half-open, covering
        [start_time, end_time]; maximal (adjacent pieces of one kind are merged); zero-length
        dwells omitted. Built on request (one entry per window of every cycle)."""
        win = []
        for c in range(self.cycles):
            base = c * self.period
            for o0, o1, const, _ in self._pattern:
                kind = "dwell" if const is not None else "motion"
                t_a = self.start_time + (base + o0)
                t_b = self.start_time + (base + o1)
                if win and win[-1][2] == kind:
                    win[-1] = (win[-1][0], t_b, kind)
                else:
                    if win:   # the previous window ends where this one starts
                        win[-1] = (win[-1][0], t_a, win[-1][2])
                    win.append((t_a, t_b, kind))
        return win

    def peak_velocity(self) -> float:
        """max |ẋ_d| over the trajectory (analytic, per segment)."""
        return max([s.peak_velocity() for s in self._cycle_segments]
                   + [abs(self.velocities[0]), abs(self.velocities[-1])])

    def peak_acceleration(self) -> float:
        """max |ẍ_d| over the trajectory (analytic, per segment)."""
        return max([s.peak_acceleration() for s in self._cycle_segments]
                   + [abs(self.accelerations[0]), abs(self.accelerations[-1])])

    def __repr__(self):
        return (f"Trajectory(waypoints={list(self.waypoints)}, move_durations="
                f"{list(self.move_durations)}, dwells={list(self.dwells)}, cycles={self.cycles}, "
                f"start_time={self.start_time}, duration={self.duration})")


# -- the reference at a time between setpoints (the controller's rule in real time) --

def reference_at(sp: tuple, t_ns: int, horizon_ns: int) -> tuple:
    """The reference ``(x_d, x_d_dot, x_d_ddot)`` at ``t_ns`` from setpoint ``sp = (stamp, x, v,
    a)``: exact at its own stamp, extrapolated (constant acceleration) within ``horizon_ns``,
    held (position, zero velocity and acceleration) beyond it."""
    dt_ns = t_ns - sp[0]
    if dt_ns == 0:
        return sp[1], sp[2], sp[3]
    if abs(dt_ns) > horizon_ns:
        return sp[1], 0.0, 0.0
    dt = seconds(dt_ns)
    return sp[1] + dt * (sp[2] + 0.5 * dt * sp[3]), sp[2] + dt * sp[3], sp[3]
