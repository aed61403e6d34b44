"""Exact integration of the stage over parts of a sample, and a fixed command delay.

:class:`PiecewiseHold` is the part of :class:`piezo_sim.core.plant.Stage` that integrates a
sample interval in pieces: a command that arrives inside the interval takes effect at that
instant (a piecewise zero-order hold: the old D/A output from the tick to the arrival, the new
one from there to the next tick), each piece integrated exactly as a whole sample is (amplifier
in closed form, the Bouc-Wen state as its exact series in ``exp(-s/tau)``, the mechanics by the
closed forms of :class:`piezo_sim.core.mechanics.Mechanics`), plus the split at a zero crossing
of ``h`` when ``gamma != 0``. The disturbances do not depend on the command, so the sample's
precomputed disturbance response is added unchanged. :class:`CommandDelay` applies the command
of sample ``k`` a fixed ``delay`` (0 to 2 sample periods) later, the same way in the in-process
loop and in the lockstep graph, so that real-time latency can be predicted deterministically.
No rclpy.
"""

from __future__ import annotations

import math

from piezo_sim.core.mechanics import series_terms

SERIES_TOL = 1e-10    # V, volt-scaled truncation bound of the Bouc-Wen series per sample
MAX_DELAY_SAMPLES = 2.0


class PiecewiseHold:
    """Mixin of ``Stage``: sub-interval integration (see the module docstring). Uses the
    stage's slots ``_a``, ``_beta``, ``_gamma``, ``_tau``, ``_T``, ``_mode``, ``_mech``,
    ``_gx``/``_gv`` and, for the pieces, ``_zx``/``_zv``/``_zsup``."""

    def _init_pieces(self, nmax: int) -> None:
        mech = self._mech
        zs = [mech.exp_gain(-n / self._tau) for n in range(nmax + 1)]
        self._zx = [z[0] for z in zs]
        self._zv = [z[1] for z in zs]
        k, m = self.params.k, self.params.m
        sk, sv = k, math.sqrt(k * m)
        # |state change| bound of one term: |z| (1 + |exp(A s)|), in volts, sup over j >= n
        grow = 1.0
        for i in range(65):
            p = mech.transition(self._T * i / 64.0)
            grow = max(grow, abs(p[0]) + abs(p[1]) * sk / sv, abs(p[2]) * sv / sk + abs(p[3]))
        mags = [max(sk * abs(zx), sv * abs(zv)) * (1.0 + grow) for zx, zv in zip(self._zx, self._zv)]
        for n in range(len(mags) - 2, -1, -1):
            mags[n] = max(mags[n], mags[n + 1])
        self._zsup = mags

    def step_piecewise(self, v_start: float, switches=()) -> None:
        """Integrate ``[t_ns, t_ns + period)`` exactly: the D/A output of ``v_start`` held until
        the first switch, then each ``(s, v_cmd)`` of ``switches`` from ``s`` seconds after
        ``t_ns`` on (``0 <= s < period``, increasing). No switches: exactly :meth:`step`."""
        if not switches:
            self.step(v_start)
            return
        vq = self.quantise_command(v_start)
        T = self._T
        tr = self._mech.transition
        u, h = self._u, self._h
        rx = rv = 0.0
        t = 0.0
        for s, v in switches:
            if not t <= s < T:
                raise ValueError(f"switch at s={s!r}: must be in [previous switch, period) = "
                                 f"[{t!r}, {T!r})")
            nxt = self.quantise_command(v)
            if s > t:
                ax, av, u, h = self._piece(s - t, u, h, vq)
                p = tr(s - t)
                rx, rv = p[0] * rx + p[1] * rv + ax, p[2] * rx + p[3] * rv + av
            vq, t = nxt, s
        ax, av, u, h = self._piece(T - t, u, h, vq)
        p = tr(T - t)
        rx, rv = p[0] * rx + p[1] * rv + ax, p[2] * rx + p[3] * rv + av
        x0, v0, j = self._x, self._v, self._j
        self._x = self._p00 * x0 + self._p01 * v0 + self._D0[j] + rx
        self._v = self._p10 * x0 + self._p11 * v0 + self._D1[j] + rv
        self._u, self._h, self._vq = u, h, vq
        self._next_sample()

    def _piece(self, dur: float, u0: float, h0: float, vq: float):
        """``(rx, rv, u1, h1)``: the response from rest of the mechanics to ``g = u - h`` over
        ``dur`` with ``vq`` held, from ``u0``, ``h0``, and ``u``, ``h`` at its end."""
        d = vq - u0
        E = math.exp(-dur / self._tau)
        om = -math.expm1(-dur / self._tau)
        mode = self._mode
        if mode == 0 or d == 0.0:
            return self._respond(dur, E, vq - h0, -d, ()) + (vq - d * E, h0)
        if mode == 2:
            ad = self._a * d
            return self._respond(dur, E, vq - h0 - ad, ad - d, ()) + (vq - d * E,
                                                                          h0 + ad * om)
        sigma = 1.0 if d > 0.0 else -1.0
        c = self._branch_c(sigma, h0)
        a = self._a
        if mode == 3:
            h1 = self._h_end(h0, c, d, om)
            if a > 0.0 and h0 != 0.0 and (h0 > 0.0) != (sigma > 0.0) and h1 * h0 <= 0.0:
                w = -h0 / a if c == 0.0 else math.log1p(-c * h0 / a) / c      # u* - u0
                t_star = -self._tau * math.log(1.0 - w / d)
                if 0.0 < t_star < dur:      # h crosses zero inside: split there
                    rx1, rv1, u_s, _ = self._piece_branch(t_star, u0, h0, vq, c)
                    rx2, rv2, u1, h1 = self._piece(dur - t_star, u_s, 0.0, vq)
                    p = self._mech.transition(dur - t_star)
                    return (p[0] * rx1 + p[1] * rv1 + rx2, p[2] * rx1 + p[3] * rv1 + rv2, u1, h1)
        return self._piece_branch(dur, u0, h0, vq, c)

    def _piece_branch(self, dur, u0, h0, vq, c):
        d = vq - u0
        E = math.exp(-dur / self._tau)
        om = -math.expm1(-dur / self._tau)
        if c == 0.0:       # h linear in u
            ad = self._a * d
            return self._respond(dur, E, vq - h0 - ad, ad - d, ()) + (vq - d * E,
                                                                          h0 + ad * om)
        q = c * d
        K = h0 - self._a / c
        em = math.expm1(-q)
        e1 = K * (em + 1.0) * q            # coefficient of E^1 in h; E^n: e1 q^(n-1)/(n-1)! ...
        out = self._respond(dur, E, vq - (h0 + K * em), -d - e1, (e1, q))
        return out + (vq - d * E, h0 + K * math.expm1(-q * om))

    def _respond(self, dur, E, a0, a1, series):
        """Response from rest to ``a0 + a1 E + sum_{n>=2} a_n E^n`` (``a_n = -e_n`` of the
        Bouc-Wen series ``e_n = e_(n-1) q/n`` when ``series = (e_1, q)``) over ``dur``."""
        zx, zv = self._zx, self._zv
        Sx = a0 * zx[0] + a1 * E * zx[1]
        Sv = a0 * zv[0] + a1 * E * zv[1]
        Zx = a0 * zx[0] + a1 * zx[1]
        Zv = a0 * zv[0] + a1 * zv[1]
        if series:
            coef, q = series
            zsup = self._zsup
            En = E
            for n in range(2, len(zx)):
                coef *= q / n
                if abs(coef) * zsup[n] <= 0.5 * SERIES_TOL and q + q <= n + 1:
                    break
                En *= E
                Sx -= coef * En * zx[n]
                Sv -= coef * En * zv[n]
                Zx -= coef * zx[n]
                Zv -= coef * zv[n]
        p = self._mech.transition(dur)
        return (Sx - (p[0] * Zx + p[1] * Zv), Sv - (p[2] * Zx + p[3] * Zv))

    # -- Bouc-Wen with gamma != 0 ----------------------------------------------------------------
    def _branch_c(self, sigma: float, h: float) -> float:
        """``c`` of ``dh/du = a - c h`` for motion direction ``sigma`` and the sign of ``h``."""
        sh = sigma if h == 0.0 else (1.0 if h > 0.0 else -1.0)  # h = 0: h moves along with u
        return self._beta * sigma + self._gamma * sh

    def _h_coeffs(self, h0: float, c: float, d: float, nmax: int):
        """Coefficients ``[e_0, e_1, ...]`` of ``h(s) = sum e_n E^n`` on one branch (``d = v_q - u_0``)."""
        a = self._a
        if c == 0.0:
            return [h0 + a * d, -a * d]
        q = c * d
        K = h0 - a / c
        em = math.expm1(-q)
        out = [h0 + K * em]
        coef = K * (em + 1.0)
        for n in range(1, nmax):
            coef *= q / n
            out.append(coef)
        return out

    def _h_end(self, h0: float, c: float, d: float, om: float) -> float:
        """``h`` after the amplifier moved by ``d * om`` on one branch."""
        if c == 0.0:
            return h0 + self._a * d * om
        return h0 + (h0 - self._a / c) * math.expm1(-c * d * om)

    def _step_general(self, x1, v1, vq, u0, h0, d):
        sigma = 1.0 if d > 0.0 else -1.0
        c1 = self._branch_c(sigma, h0)
        a = self._a
        gx, gv = self._gx, self._gv
        if c1 == 0.0:                          # |gamma| = beta on this branch: h linear in u
            ad = a * d
            x1 -= (h0 + ad) * gx[0] - ad * gx[1]
            v1 -= (h0 + ad) * gv[0] - ad * gv[1]
        else:                                  # as in step() for gamma = 0, with this c
            q = c1 * d
            K = h0 - a / c1
            em = math.expm1(-q)
            c0 = h0 + K * em
            coef = K * (em + 1.0) * q
            x1 -= c0 * gx[0] + coef * gx[1]
            v1 -= c0 * gv[0] + coef * gv[1]
            gsup = self._gsup
            for n in range(2, self._nmax):
                coef *= q / n
                if abs(coef) * gsup[n] <= 0.5 * SERIES_TOL and q + q <= n + 1:
                    break
                x1 -= coef * gx[n]
                v1 -= coef * gv[n]
        h1 = self._h_end(h0, c1, d, self._omET)
        if not (a > 0.0 and h0 != 0.0 and (h0 > 0.0) != (sigma > 0.0) and h1 * h0 <= 0.0):
            return x1, v1, h1
        # h crosses zero inside the sample (it moves towards 0 and dh/du = a there): split at u*
        w = -h0 / a if c1 == 0.0 else math.log1p(-c1 * h0 / a) / c1     # u* - u0
        e_star = 1.0 - w / d                                            # E(t*)
        t_star = -self._tau * math.log(e_star)
        dur = max(0.0, self._T - t_star)   # rounding could put t* a hair past the end
        d_star = d - w                                                  # v_q - u*
        c2 = self._beta * sigma + self._gamma * sigma
        n = series_terms(max(c1 * d_star, c2 * d_star, 0.0)) + 1
        old = self._h_coeffs(0.0, c1, d_star, n)   # branch 1 continued past t* (h(t*) = 0)
        new = self._h_coeffs(0.0, c2, d_star, n)   # the true branch after t*
        size = max(len(old), len(new))
        old += [0.0] * (size - len(old))
        new += [0.0] * (size - len(new))
        delta = [o - nw for o, nw in zip(old, new)]   # g contains -h: input old - new from t*
        rates = [-i / self._tau for i in range(size)]
        corr = self._mech.exp_series(rates, delta, dur)
        x1 += float(corr[0])
        v1 += float(corr[1])
        h1 = self._h_end(0.0, c2, d_star, -math.expm1(-dur / self._tau))
        return x1, v1, h1


class CommandDelay:
    """The command of sample ``k`` applied ``delay`` sample periods after ``t_k``
    (``0 <= delay <= 2``; commands before sample 0 are 0 V). ``step(stage, v)`` integrates the
    interval after sample ``k`` given the command ``v`` computed from it: whole delays hold the
    command of sample ``k - n`` (``stage.step``), fractional ones switch inside the interval
    (``stage.step_piecewise``). ``delay = 0`` is ``stage.step(v)`` itself."""

    def __init__(self, delay: float, period_s: float):
        if not 0.0 <= delay <= MAX_DELAY_SAMPLES:
            raise ValueError(f"command delay {delay!r}: must be in [0, {MAX_DELAY_SAMPLES:g}] "
                             "samples")
        n = int(math.floor(delay))
        self.delay = float(delay)
        self._s = (delay - n) * period_s
        self._hist = [0.0] * (n + 1)      # commands of samples k-n-1 .. k-1

    def step(self, stage, v: float) -> None:
        if self.delay == 0.0:
            stage.step(v)
            return
        hist = self._hist
        hist.append(v)
        old = hist.pop(0)
        if self._s == 0.0:
            stage.step(hist[0])
        else:
            stage.step_piecewise(old, ((self._s, hist[0]),))


__all__ = ["CommandDelay", "MAX_DELAY_SAMPLES", "PiecewiseHold", "SERIES_TOL"]
