"""Eq. (2) with Bouc-Wen hysteresis, sampled: the model the identification fits and tunes on.

``m x_ddot + b x_dot + k x + v_h + v_dc = u`` with ``h_dot = a u_dot - beta |u_dot| h -
gamma u_dot |h|`` (``v_h = h``), driven by the stack voltage ``u``. The command ``v`` is held over
each sample (zero-order hold), or from the instant it took effect (:class:`Commands`: a
real-time loop's late writes). ``u`` either equals the held command (ideal amplifier) or follows
it with a known first-order lag ``tau`` (the amplifier's bandwidth is a datasheet figure, not
identified). Along the monotone path of ``u`` in one sample, ``dh/du = a - c h`` with
``c = beta sgn(du) + gamma sgn(h)``, solved exactly (a sign change of ``h`` splits the branch);
the mechanics are integrated exactly for the drive ``g(s) = u(s) - h(s) - v_dc``. With the
amplifier's lag, ``u(s) = v - d E(s)``, ``E(s) = exp(-s/tau)``, so ``h(s) = a/c + K exp(-q)
exp(q E(s))`` (``K = h_0 - a/c``, ``q = c d``) is the power series ``sum_n K exp(-q) q^n/n!
E(s)^n`` of the exponentials ``exp(-n s/tau)``; :func:`simulate` keeps its first
:data:`SERIES_TERMS` powers and folds the rest into the last (exact at the sample's start); a
sample in which ``h`` changes sign, and :class:`ModelStage`, take ``h(s)`` as moving with
``E(s)`` alone (first order in ``beta |d|``). ``v_dc`` stands for every constant voltage
(``v_dc + f_e``): the two
cannot be told apart from the response. Pure numpy/scipy, no simulator and no rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm
from scipy.signal import lfilter

NAMES = ("m", "b", "k", "a", "beta", "gamma", "v_dc")
SERIES_TERMS = 6    # powers E^1 .. E^6 of the amplifier's exponential in h(s)


@dataclass(frozen=True)
class Model:
    """The parameters of eq. (2) + Bouc-Wen (volts, metres, seconds)."""

    m: float
    b: float
    k: float
    a: float = 0.0
    beta: float = 0.0
    gamma: float = 0.0
    v_dc: float = 0.0

    def as_vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in NAMES], dtype=float)

    @classmethod
    def from_vector(cls, vec) -> "Model":
        return cls(*(float(v) for v in vec))

    def with_(self, **kw) -> "Model":
        return replace(self, **kw)

    def poles(self) -> tuple:
        """The two poles of ``m s^2 + b s + k`` (1/s), sorted by real part, slow first."""
        r = np.roots([self.m, self.b, self.k])
        return tuple(sorted(r, key=lambda z: -z.real))


def discretise(model: Model, T: float, tau: float = 0.0, terms: int = 1) -> tuple:
    """``(Phi, G0, G1, .., G_terms)``: ``[x, x_dot]_{k+1} = Phi s_k + sum_n G_n c_n`` for the
    drive ``g(s) = sum_n c_n exp(-n s/tau)`` over one sample (``G_n = 0``, n >= 1, when
    ``tau = 0``)."""
    m, b, k = model.m, model.b, model.k
    size = 2 + terms + 1
    big = np.zeros((size, size))
    big[:2, :2] = [[0.0, 1.0], [-k / m, -b / m]]
    big[1, 2:] = 1.0 / m      # input n: exp(-n s/tau)
    if tau > 0.0:
        for j in range(1, terms + 1):
            big[2 + j, 2 + j] = -j / tau
    e = expm(big * T)
    Gs = [e[:2, 2 + j] if (tau > 0.0 or j == 0) else np.zeros(2) for j in range(terms + 1)]
    return (e[:2, :2], *Gs)


def _h_branch(h0: float, du: float, a: float, beta: float, gamma: float) -> float:
    """``h`` after ``u`` moved monotonically by ``du`` from ``h0`` (exact, splits at h = 0)."""
    if du == 0.0:
        return h0
    sigma = 1.0 if du > 0.0 else -1.0
    sh = sigma if h0 == 0.0 else (1.0 if h0 > 0.0 else -1.0)
    c = beta * sigma + gamma * sh
    if c == 0.0:
        h1 = h0 + a * du
    else:
        h1 = a / c + (h0 - a / c) * math.exp(-c * du)
    if gamma != 0.0 and h0 != 0.0 and h1 * h0 < 0.0 and a > 0.0:
        return _past_zero(h0, du, a, beta, gamma, c, sigma)
    return h1


def _past_zero(h0: float, du: float, a: float, beta: float, gamma: float, c: float,
               sigma: float) -> float:
    """``h`` after a monotone move ``du`` (direction ``sigma``) from ``h0`` that crosses
    ``h = 0``: the branch of rate ``c`` up to the crossing, then that of ``(beta + gamma)
    sigma`` (``a > 0``)."""
    w = -h0 / a if c == 0.0 else math.log1p(-c * h0 / a) / c   # u* - u0, h(u*) = 0
    c2 = (beta + gamma) * sigma
    rest = du - w
    return a * rest if c2 == 0.0 else (a / c2) * (1.0 - math.exp(-c2 * rest))


def _drive_terms(vl: list, T: float, tau: float, a: float, beta: float, gamma: float,
                 u0: float, h0: float, terms: int, lengths=None) -> tuple:
    """``drive`` without ``v_dc`` (``C[:, 0]`` is ``v - h_inf``): ``(C, u, h)`` of the held
    commands ``vl`` (a list of floats), each held for ``T`` or for its own ``lengths[i]`` (s);
    the branch of ``h`` is solved inline, as :func:`_h_branch` solves it (which it calls where
    ``c = 0`` or the sign of ``du`` differs)."""
    n = len(vl)
    if lengths is None:
        ets = [math.exp(-T / tau) if tau > 0.0 else 0.0] * n
    else:
        ets = [math.exp(-L / tau) if tau > 0.0 else 0.0 for L in lengths]
    c0, c1, ds, qs, ks = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
    us, hs = [0.0] * n, [0.0] * n
    u, h = u0, h0
    hyst = a != 0.0 or beta != 0.0
    series = tau > 0.0 and terms > 1 and hyst
    lag = tau > 0.0
    split = gamma != 0.0 and a > 0.0       # h may change sign within a sample
    branch, past_zero = _h_branch, _past_zero
    exp = math.exp
    for i, vq in enumerate(vl):
        us[i] = u
        hs[i] = h
        d = vq - u
        c = 0.0
        if not hyst:
            h_inf = 0.0
        elif d == 0.0:
            h_inf = h
        else:
            sigma = 1.0 if d > 0.0 else -1.0
            c = beta * sigma + gamma * (sigma if h == 0.0 else (1.0 if h > 0.0 else -1.0))
            if c == 0.0:
                h_inf = branch(h, d, a, beta, gamma)
            else:
                ac = a / c
                K = h - ac
                e = exp(-c * d)
                h_inf = ac + K * e
                if split and h != 0.0 and h_inf * h < 0.0:     # h crosses 0 (as _h_branch)
                    h_inf = past_zero(h, d, a, beta, gamma, c, sigma)
                if series:
                    # c of the sample's start (with gamma != 0 and a sign change of h: approximate)
                    ds[i], qs[i], ks[i] = d, c * d, K * e
        c0[i] = vq - h_inf
        c1[i] = h_inf - h - d
        if lag:
            u_next = vq - d * ets[i]
            if hyst:
                du = u_next - u
                if du == 0.0:
                    pass
                elif c != 0.0 and (du > 0.0) == (d > 0.0):
                    h1 = ac + K * exp(-c * du)
                    if split and h != 0.0 and h1 * h < 0.0:
                        h1 = past_zero(h, du, a, beta, gamma, c, sigma)
                    h = h1
                else:
                    h = branch(h, du, a, beta, gamma)
            else:
                h = 0.0
            u = u_next
        else:
            u, h = vq, h_inf
    C = np.zeros((n, terms + 1))
    C[:, 0] = c0
    C[:, 1] = c1
    if series:
        ks_a = np.array(ks)
        on = ks_a != 0.0
        d_a, q_a, term = np.array(ds)[on], np.array(qs)[on], ks_a[on]
        rest = C[on, 1] + d_a                # h_inf - h: the sum of the E^n coefficients of -h
        for j in range(1, terms):
            term = term * (q_a / j)          # K exp(-q) q^j / j!
            C[on, j] = -term - (d_a if j == 1 else 0.0)
            rest = rest + term
        C[on, terms] = rest
    return C, np.array(us), np.array(hs)


def drive(model: Model, v, T: float, tau: float = 0.0, u0: float = 0.0, h0: float = 0.0,
          terms: int = 1):
    """Per-sample drive coefficients ``(C, u, h)``: ``C[:, n]`` the coefficient of
    ``exp(-n s/tau)``, ``n = 0..terms`` (module docstring), and the stack voltage and ``h`` at
    each sample start, for held commands ``v``."""
    C, us, hs = _drive_terms(np.asarray(v, dtype=float).tolist(), T, tau, model.a, model.beta,
                             model.gamma, u0, h0, terms)
    C[:, 0] -= model.v_dc
    return C, us, hs


class Commands(NamedTuple):
    """Commands at the instants they took effect: ``k[i]`` the sample interval command ``i``
    took effect in (non-decreasing), ``s[i]`` when inside it (s, in ``[0, T)``, increasing
    within an interval), ``v[i]`` its value (V). Between two, the stage holds the first; before
    the first, the rest it started from (``u0``)."""

    k: np.ndarray
    s: np.ndarray
    v: np.ndarray

    @classmethod
    def at(cls, v, switch) -> "Commands":
        """One command per interval, ``v[k]`` taking effect ``switch`` (s; one for all, or one
        per interval) into interval ``k``."""
        v = np.asarray(v, dtype=float)
        s = np.broadcast_to(np.asarray(switch, dtype=float), v.shape).copy()
        return cls(np.arange(len(v)), s, v.copy())

    @property
    def inside(self) -> np.ndarray:
        """The instants (s) of the commands that took effect inside their intervals."""
        return self.s[self.s > 0.0]


class Simulator:
    """:func:`simulate` for one command sequence ``v`` (and ``T``, ``x0``, ``tau``, ``u0``,
    ``h0``), called with a model: ``Simulator(v, T, x0, tau)(model)`` is ``simulate(model, v, T,
    x0, tau)`` bit for bit. It keeps the drive of the last ``keep`` hysteresis parameters
    ``(a, beta, gamma)``, which is all of the drive that is not linear in ``v_dc``, so models that
    differ only in ``m``, ``b``, ``k`` or ``v_dc`` (a fit's finite differences) reuse it.

    ``commands`` (:class:`Commands`): the commands at the instants they took effect, any number
    in an interval (``v``, one per interval, is then only the count of intervals). Each command's
    drive (the amplifier, ``h``) is expanded from its own instant to the next command's, and the
    mechanics take it piece by piece, one piece per interval it covers, in the modal
    coordinates of ``m s^2 + b s + k``, so that the sum over the pieces stays two first-order
    filters (:meth:`_pieces`). ``None``, or every command at the start of its interval: ``v``
    held per sample, each expanded from its interval's start, and the filters of the whole
    sample."""

    def __init__(self, v, T: float, x0: float = 0.0, tau: float = 0.0, u0: float = 0.0,
                 h0: float = 0.0, keep: int = 4, commands: Commands | None = None):
        self.v = np.asarray(v, dtype=float)
        self._vl = self.v.tolist()
        self.T, self.x0, self.tau, self.u0, self.h0 = T, x0, tau, u0, h0
        self.terms = SERIES_TERMS if tau > 0.0 else 1
        self.keep = keep
        self._drives = {}
        self._ce = {}
        self._lengths = None           # how long each command holds (None: T each)
        self.pieces = None
        if commands is not None and np.any(np.asarray(commands.s) > 0.0):
            self._segments(commands)

    def _segments(self, cmd: Commands) -> None:
        """The drive's commands and their pieces (module docstring of :meth:`_pieces`)."""
        T, n = self.T, len(self.v)
        k = np.asarray(cmd.k, dtype=np.int64)
        s = np.asarray(cmd.s, dtype=float)
        v = np.asarray(cmd.v, dtype=float)
        if not (len(k) == len(s) == len(v)) or len(k) == 0:
            raise ValueError("commands: k, s and v must be of one length, at least one")
        if not np.all((s >= 0.0) & (s < T)) or np.any(k < 0) or np.any(k >= n):
            raise ValueError(f"commands: every instant must be in [0, T) = [0, {T!r}) of one "
                             f"of the {n} intervals")
        order = k * T + s
        if np.any(np.diff(order) < 0.0):
            raise ValueError("commands: not in time order")
        keep = np.ones(len(v), bool)
        keep[1:] = v[1:] != v[:-1]                  # the same value again changes nothing
        if not (k[0] == 0 and s[0] == 0.0):          # before the first: the rest at u0
            k, s, v = np.r_[0, k], np.r_[0.0, s], np.r_[self.u0, v]
            keep = np.r_[True, v[1] != self.u0, keep[1:]]
        k, s, v = k[keep], s[keep], v[keep]
        start = k * T + s
        end = np.r_[start[1:], n * T]
        self._vl, self._lengths = v.tolist(), (end - start).tolist()
        # the intervals each command covers: from its own to the one its successor starts in
        last = np.where(np.r_[s[1:], 0.0] > 0.0, np.r_[k[1:], n], np.r_[k[1:], n] - 1)
        last = np.maximum(last, k)
        count = last - k + 1
        seg = np.repeat(np.arange(len(k)), count)
        kk = k[seg] + np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count)
        lo = np.maximum(start[seg], kk * T)
        hi = np.minimum(end[seg], (kk + 1) * T)
        on = (hi > lo) & (kk < n)
        self.pieces = (seg[on], kk[on], (hi - lo)[on], ((kk + 1) * T - hi)[on],
                       (lo - start[seg])[on])

    def drive(self, model: Model) -> np.ndarray:
        """``C`` of :func:`drive` without ``v_dc`` (shared: not to be written to); with
        ``commands``, one row per command, from the instant it took effect."""
        key = (model.a, model.beta, model.gamma)
        C = self._drives.pop(key, None)
        if C is None:
            C = _drive_terms(self._vl, self.T, self.tau, model.a, model.beta, model.gamma,
                             self.u0, self.h0, self.terms, self._lengths)[0]
            if len(self._drives) >= self.keep:
                del self._drives[next(iter(self._drives))]     # the least recently used
        self._drives[key] = C
        return C

    def __call__(self, model: Model) -> np.ndarray:
        if self.pieces is not None:
            return self._pieces(model)
        v, T, x0 = self.v, self.T, self.x0
        Phi, *Gs = discretise(model, T, self.tau, self.terms)
        C = self.drive(model)
        # state-space -> two SISO filters on x (input delayed by one sample: x_{k+1} depends
        # on c_k)
        out = np.empty(len(v))
        out[0] = x0
        if len(v) == 1:
            return out
        tr, det = Phi[0, 0] + Phi[1, 1], Phi[0, 0] * Phi[1, 1] - Phi[0, 1] * Phi[1, 0]
        den = np.array([1.0, -tr, det])

        def num(G):   # C (zI - Phi)^-1 G with C = [1, 0], times z^-1 already in the filter form
            return np.array([0.0, G[0], G[1] * Phi[0, 1] - G[0] * Phi[1, 1]])

        delta = np.zeros(len(v))
        delta[0] = 1.0
        y = sum(lfilter(num(G), den, C[:, j] - model.v_dc if j == 0 else C[:, j])
                for j, G in enumerate(Gs))
        # free response from x0 at rest: x_0 = x0, x_1 = Phi00 x0, then the recursion of den
        free = lfilter([x0, Phi[0, 0] * x0 - tr * x0], den, delta)
        out[:] = free
        out[1:] += y[1:len(v)] if len(y) >= len(v) else y[1:]
        return out

    def _pieces(self, model: Model) -> np.ndarray:
        """Positions at the sample instants of the commands at their own instants. In the
        modal coordinates ``z_j`` of ``m s^2 + b s + k`` (poles ``p_j``, ``x = z_1 + z_2``) a
        piece of length ``L`` of interval ``k``, ``R`` before its end, of a command whose drive
        is ``sum_n c_n exp(-q_n s)`` from its own instant (``q_n = n / tau``), ``e`` after it,
        adds ``beta_j exp(p_j R) sum_n c_n exp(-q_n e) phi(p_j, q_n, L)`` to ``z_j`` at the
        interval's end, ``phi = int_0^L exp(p (L - s)) exp(-q s) ds = (exp(p L) - exp(-q L)) /
        (p + q)``; between the intervals ``z_j`` is the first-order filter of ``exp(p_j T)``.
        ``v_dc``, constant over the whole interval, adds ``-v_dc phi(p_j, 0, T)``."""
        T, n = self.T, len(self.v)
        Cp, CEp = self._piece_drive(model)
        _, kk, L, R, _ = self.pieces
        q = self._q
        m, b, k = model.m, model.b, model.k
        disc = b * b - 4.0 * m * k
        root = math.sqrt(disc) if disc >= 0.0 else complex(0.0, math.sqrt(-disc))
        p = [(-b + root) / (2.0 * m), (-b - root) / (2.0 * m)]
        gap = p[0] - p[1]
        if abs(gap) < 1e-6 * abs(p[0]):       # a double pole: split it (an O(gap^2) change)
            mid = 0.5 * (p[0] + p[1])
            p = [mid * (1 + 5e-7), mid * (1 - 5e-7)]
            gap = p[0] - p[1]
        beta = [1.0 / (m * gap), -1.0 / (m * gap)]          # V^-1 [0, 1/m], V = [[1, 1], p]
        z0 = [-p[1] * self.x0 / gap, p[0] * self.x0 / gap]  # V^-1 [x0, 0]
        x = np.zeros(n)
        for j in range(2):
            pj = p[j]
            x_pq = pj + q
            if np.min(np.abs(x_pq)) * T < 1e-3:     # p_j + q_n near 0: the difference cancels
                per = np.exp(pj * R) * np.sum(Cp * _phi(pj, q, L), axis=1)
            else:
                w = 1.0 / x_pq
                per = np.exp(pj * R) * (np.exp(pj * L) * (Cp @ w) - CEp @ w)
            if np.iscomplexobj(per):
                u = (np.bincount(kk, per.real, n) + 1j * np.bincount(kk, per.imag, n))
            else:
                u = np.bincount(kk, per, n)
            a = np.exp(pj * T)
            u = beta[j] * (u - model.v_dc * (a - 1.0) / pj)
            z = np.empty(n, dtype=u.dtype)
            z[0] = z0[j]
            if n > 1:
                z[1:] = lfilter([1.0], [1.0, -a], u[:-1], zi=[a * z0[j]])[0]
            x += z.real
        return x

    def _piece_drive(self, model: Model) -> tuple:
        """The pieces' drive without ``v_dc``: ``(C, C E(L))``, each piece's command's
        coefficients carried to the piece's start (``exp(-q_n e)``) and those times
        ``exp(-q_n L)``; kept with the drive (none of it depends on m, b, k)."""
        C = self.drive(model)
        got = self._ce.get(id(C))
        if got is None or got[0] is not C:
            q = (np.array([0.0] + [j / self.tau for j in range(1, C.shape[1])])
                 if self.tau > 0.0 else np.zeros(1))
            self._q = q
            seg, _, L, _, e = self.pieces
            Cp = C[seg, :len(q)] * np.exp(-np.outer(e, q))
            got = (C, Cp, Cp * np.exp(-np.outer(L, q)))
            if len(self._ce) >= self.keep:
                del self._ce[next(iter(self._ce))]
            self._ce[id(C)] = got
        return got[1:]


def _phi(p: complex, q: np.ndarray, L: np.ndarray) -> np.ndarray:
    """``int_0^L exp(p (L - s)) exp(-q s) ds`` for each ``L`` (rows) and ``q`` (columns):
    ``(exp(p L) - exp(-q L)) / (p + q)``, the difference of two decaying exponentials, and
    near ``p + q = 0`` ``exp(p L) L expm1(z) / z`` with ``z = -(p + q) L``."""
    L = np.asarray(L, dtype=float)[:, None]
    x = p + q[None, :]
    z = -x * L
    far = np.abs(z) > 0.5
    ep = np.exp(p * L)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        diff = (ep - np.exp(-q[None, :] * L)) / x
        zz = np.where(far | (z == 0), 1.0, z)
        rel = np.where(z == 0, 1.0, np.expm1(zz) / zz)
    return np.where(far, diff, ep * L * rel)


def simulate(model: Model, v, T: float, x0: float = 0.0, tau: float = 0.0,
             u0: float = 0.0, h0: float = 0.0) -> np.ndarray:
    """Positions ``x(t_k)``, ``k = 0..len(v)-1``, from rest at ``x0`` (``x_dot = 0``), for the
    command ``v[k]`` held over ``[t_k, t_k + T)`` (:class:`Simulator`, to simulate one ``v``
    for many models)."""
    return Simulator(v, T, x0, tau, u0, h0, keep=1)(model)


def static_loop(model: Model, v_lo: float, v_hi: float, points: int = 400, cycles: int = 3):
    """The periodic quasi-static loop between ``v_lo`` and ``v_hi``: ``(u, x)`` of the last
    cycle (rising then falling branch) with ``x = (u - h(u) - v_dc) / k``."""
    up = np.linspace(v_lo, v_hi, points)
    path = np.concatenate([np.linspace(0.0, v_lo, points)]
                          + [np.concatenate([up, up[::-1]])] * cycles)
    h = 0.0
    hs = np.empty(len(path))
    prev = 0.0
    for i, u in enumerate(path):
        h = _h_branch(h, u - prev, model.a, model.beta, model.gamma)
        hs[i] = h
        prev = u
    n = 2 * points
    u = path[-n:]
    x = (u - hs[-n:] - model.v_dc) / model.k
    return u, x


def loop_area(model: Model, v_lo: float, v_hi: float) -> float:
    """Area (V m) of the periodic quasi-static loop in the (u, x) plane (shoelace formula)."""
    u, x = static_loop(model, v_lo, v_hi)
    return float(abs(0.5 * np.sum(u * np.roll(x, -1) - np.roll(u, -1) * x)))


class ModelStage:
    """A stage made of :class:`Model` for closed-loop runs: ``measure()``, ``step(v)``,
    ``x``, ``t_ns`` as the simulator's, with the amplifier's clamp ``[v_min, v_max]``."""

    def __init__(self, model: Model, fs: float, tau: float = 0.0, v_min: float = -20.0,
                 v_max: float = 120.0, x0: float | None = None):
        from piezo_control.core.timebase import period_ns
        self.model = model
        self.period_ns = period_ns(fs)
        self._T = self.period_ns * 1e-9
        self._tau = tau
        self._ET = math.exp(-self._T / tau) if tau > 0.0 else 0.0
        Phi, G0, G1 = discretise(model, self._T, tau)
        self._P = Phi.tolist()
        self._G0 = G0.tolist()
        self._G1 = G1.tolist()
        self.v_min, self.v_max = v_min, v_max
        self.t_ns = 0
        self.x = (-model.v_dc / model.k) if x0 is None else x0
        self._v = 0.0
        self._u = 0.0
        self._h = 0.0

    def measure(self) -> float:
        return self.x

    def step(self, v_cmd: float) -> None:
        vq = min(max(v_cmd, self.v_min), self.v_max)
        mdl = self.model
        d = vq - self._u
        h0 = self._h
        h_inf = _h_branch(h0, d, mdl.a, mdl.beta, mdl.gamma)
        c0 = vq - h_inf - mdl.v_dc
        c1 = -(d - (h_inf - h0))
        P, G0, G1 = self._P, self._G0, self._G1
        x, v = self.x, self._v
        self.x = P[0][0] * x + P[0][1] * v + G0[0] * c0 + G1[0] * c1
        self._v = P[1][0] * x + P[1][1] * v + G0[1] * c0 + G1[1] * c1
        if self._tau > 0.0:
            u_next = vq - d * self._ET
            self._h = _h_branch(h0, u_next - self._u, mdl.a, mdl.beta, mdl.gamma)
            self._u = u_next
        else:
            self._u, self._h = vq, h_inf
        self.t_ns += self.period_ns


__all__ = ["Commands", "Model", "ModelStage", "NAMES", "Simulator", "discretise", "drive",
           "loop_area", "simulate", "static_loop"]
