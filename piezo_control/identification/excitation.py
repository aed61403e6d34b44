"""Excitation for identification: a ramp from rest, quasi-static loops, a staircase of steps, a
chirp and a random binary sequence, all inside ``[v_lo, v_hi]``, checked against the stage's
safe range before it starts.

The loops of two amplitudes determine the Bouc-Wen ``a``, ``beta`` (and ``gamma``) and ``k``; the
steps (each held long against the slow pole) give ``k``, ``b`` and ``v_dc``; the chirp (up to
``chirp_f1_hz``) gives the dynamics: it sweeps the whole ``[v_lo, v_hi]`` by default, since the
mass shows only at its top frequencies, where the displacement is small, and the intervals of m
and b narrow in proportion to its amplitude. The random binary sequence (``binary_s`` long,
switching between ``v_lo`` and ``v_hi`` with probability one half every ``binary_hold``
samples, from a fixed seed) puts the whole range's power up to the Nyquist frequency, where the
mass shows: per second it carries twice the chirp's power (a square of the full range against a
sine of half of it), spread evenly over every frequency. :func:`check` refuses a command
sequence whose voltage leaves
``[v_min, v_max]`` or whose displacement, predicted from the conservative static gain bound
``x in [gain_min v - offset_max, gain_max v + offset_max]``, leaves ``[x_min, x_max]``: the
prediction is the only knowledge of the stage there is before it has been identified. The
identify node's ``[x_min, x_max]`` are the controller's travel limits (``position_min``,
``position_max``, per joint); there the range is widened to hold the rest's own prediction
(``rest``: the stage starts and ends at ``v_rest``, and is held there while another joint is
excited): with ``gain_min = 0`` the bound says the stage may not move at all, so the rest is
predicted ``offset_max`` either side of zero, and a lower limit at the sensor's zero would
refuse every excitation, although only a command below the rest can move the stage further
down than it already is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class ExcitationError(ValueError):
    """An excitation that would leave the safe range, or a bad design parameter."""


@dataclass(frozen=True)
class Limits:
    """Safe range of the stage: voltage (V), displacement (m), static gain bounds (m/V)."""

    v_min: float = 0.0
    v_max: float = 100.0
    x_min: float = -50e-6        # m: below the sensor's zero only the reading clips
    x_max: float = 45e-6
    gain_min: float = 0.0         # m/V: the stiffest stage with the most hysteresis
    gain_max: float = 1.0e-6      # m/V: the softest stage (45 um at 100 V is 0.45 um/V)
    offset_max: float = 5e-6      # m: |v_dc + f_e| / k at most

    def __post_init__(self):
        for name in ("v_min", "v_max", "x_min", "x_max", "gain_min", "gain_max", "offset_max"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ExcitationError(f"limits.{name}={value!r}: must be a finite number")
        if not self.v_min < self.v_max or not self.x_min < self.x_max:
            raise ExcitationError("limits: need v_min < v_max and x_min < x_max")
        if not 0.0 <= self.gain_min <= self.gain_max or self.gain_max <= 0.0:
            raise ExcitationError("limits: need 0 <= gain_min <= gain_max, gain_max > 0")
        if self.offset_max < 0.0:
            raise ExcitationError("limits.offset_max must be >= 0")


@dataclass(frozen=True)
class Design:
    """The excitation's shape (volts, seconds, hertz)."""

    v_lo: float = 20.0
    v_hi: float = 34.0
    v_rest: float = 0.0           # where the stage is before and after
    loop_hz: float = 5.0          # quasi-static triangle loops
    loops: int = 2
    step_hold_s: float = 0.025
    chirp_f0_hz: float = 2.0
    chirp_f1_hz: float = 1250.0
    chirp_s: float = 1.5
    chirp_share: float = 0.5      # the chirp's amplitude, as a share of v_hi - v_lo (<= 0.5)
    binary_s: float = 4.0         # the random binary sequence's duration (0: none)
    binary_hold: int = 1          # samples per random binary value
    binary_seed: int = 1


def predicted_range(v, limits: Limits) -> tuple:
    """``(x_low, x_high)`` the static gain bound allows for the commands ``v``."""
    v = np.asarray(v, dtype=float)
    lo, hi = float(v.min()), float(v.max())
    gains = (limits.gain_min, limits.gain_max)
    xs = [g * u for g in gains for u in (lo, hi)]
    return min(xs) - limits.offset_max, max(xs) + limits.offset_max


def check(v, limits: Limits, rest: float | None = None, what: str = "") -> None:
    """Raise :class:`ExcitationError` unless every command and the predicted displacement are
    inside the limits (called before a single sample is sent). ``rest``: the voltage the stage
    rests at, whose own predicted range widens ``[x_min, x_max]`` (see the module docstring);
    ``what`` names the limits in the message (``"the travel limits of joint 'y'"``)."""
    v = np.asarray(v, dtype=float)
    if v.size == 0 or not np.all(np.isfinite(v)):
        raise ExcitationError("excitation: empty or not finite")
    if v.min() < limits.v_min or v.max() > limits.v_max:
        raise ExcitationError(f"excitation refused: voltage {v.min():.3g}..{v.max():.3g} V leaves "
                              f"the limits {limits.v_min:g}..{limits.v_max:g} V")
    x_lo, x_hi = predicted_range(v, limits)
    lo, hi, at_rest = limits.x_min, limits.x_max, ""
    if rest is not None:
        r_lo, r_hi = predicted_range([rest], limits)
        lo, hi = min(lo, r_lo), max(hi, r_hi)
        at_rest = f" (or as far as the rest at {rest:g} V: {r_lo * 1e6:.3g}..{r_hi * 1e6:.3g} um)"
    if x_lo < lo or x_hi > hi:
        raise ExcitationError(
            f"excitation refused: predicted displacement {x_lo * 1e6:.3g}..{x_hi * 1e6:.3g} um "
            f"(gain {limits.gain_min:g}..{limits.gain_max:g} m/V, offset "
            f"{limits.offset_max * 1e6:g} um) leaves {what + ' ' if what else ''}"
            f"{limits.x_min * 1e6:.4g}..{limits.x_max * 1e6:.4g} um{at_rest}; lower v_hi / raise "
            "v_lo, or give tighter gain bounds")


def _ramp(a, b, n):
    return np.linspace(a, b, max(2, n), endpoint=False)


def design(d: Design, fs: float, limits: Limits, rest: bool = False,
           what: str = "") -> np.ndarray:
    """The command sequence (one value per sample at ``fs``), checked by :func:`check`
    (``rest``: with ``d.v_rest``'s own range allowed; ``what``: as there)."""
    if not fs > 0 or not math.isfinite(fs):
        raise ExcitationError(f"fs={fs!r}: must be > 0")
    if not d.v_lo < d.v_hi:
        raise ExcitationError(f"v_lo={d.v_lo!r} must be < v_hi={d.v_hi!r}")
    if not 0 < d.chirp_f0_hz < d.chirp_f1_hz <= fs / 2:
        raise ExcitationError("chirp: need 0 < chirp_f0_hz < chirp_f1_hz <= fs/2")
    n = lambda s: int(round(s * fs))   # noqa: E731
    lo, hi = d.v_lo, d.v_hi
    span = hi - lo
    mid = 0.5 * (lo + hi)
    parts = [np.full(n(0.02), d.v_rest), _ramp(d.v_rest, lo, n(0.1)), np.full(n(0.05), lo)]
    half = n(0.5 / d.loop_hz)
    for amp in [1.0] * d.loops + [0.5, 0.25]:    # loops of full, half and quarter amplitude
        top = lo + amp * span
        parts += [_ramp(lo, top, half), _ramp(top, lo, half)]
    for level in (0.25, 0.75, 0.5, 1.0, 0.0, 0.6, 0.3, 0.9, 0.1, 0.5):   # staircase
        parts.append(np.full(n(d.step_hold_s), lo + level * span))
    tc = np.arange(n(d.chirp_s)) / fs
    rate = (d.chirp_f1_hz - d.chirp_f0_hz) / d.chirp_s
    phase = 2 * math.pi * (d.chirp_f0_hz * tc + 0.5 * rate * tc ** 2)
    if not 0.0 < d.chirp_share <= 0.5:
        raise ExcitationError(f"chirp_share={d.chirp_share!r}: must be in (0, 0.5]")
    parts.append(mid + d.chirp_share * span * np.sin(phase))
    if not (d.binary_s >= 0.0 and math.isfinite(d.binary_s)) or int(d.binary_hold) < 1:
        raise ExcitationError("random binary: need binary_s >= 0 and binary_hold >= 1")
    nb = n(d.binary_s)
    if nb > 0:
        hold = int(d.binary_hold)
        bits = np.random.default_rng(d.binary_seed).integers(0, 2, -(-nb // hold))
        parts += [np.full(n(0.01), mid), np.where(np.repeat(bits, hold)[:nb] > 0, hi, lo)]
    parts += [np.full(n(0.02), mid), _ramp(mid, d.v_rest, n(0.1)), np.full(n(0.02), d.v_rest)]
    v = np.concatenate(parts)
    check(v, limits, d.v_rest if rest else None, what)
    return v


__all__ = ["Design", "ExcitationError", "Limits", "check", "design", "predicted_range"]
