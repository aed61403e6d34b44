"""The stability conditions (32), (34) of the paper's proof and its Lyapunov functions.

``check_stability(gains, m_hat, b_hat, k_hat)`` tests the gain conditions (32) and (34) and
``m* = m - m_eq > 0`` for a plant estimate and reports every inequality with its margin;
``lyapunov`` evaluates u1 (31)/(28), u2 (35) and u3 (39) at a state of the closed loop, for
the tests of the proof's claims. The law itself is in ``law.py``; plain Python.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from piezo_control.core.law import Gains, rho, s
from piezo_control.core.rules import real


class Condition(NamedTuple):
    """One inequality ``lhs > rhs``; ``margin = lhs - rhs``."""
    label: str
    lhs: float
    rhs: float
    margin: float
    ok: bool


@dataclass
class StabilityReport:
    """Result of ``check_stability``: ``ok`` iff every condition holds."""
    ok: bool
    conditions: list = field(default_factory=list)

    def failures(self) -> list:
        """The conditions that do not hold."""
        return [c for c in self.conditions if not c.ok]

    def __str__(self) -> str:
        lines = ["stability conditions (32), (34): " + ("all hold" if self.ok else
                 f"{len(self.failures())} FAIL")]
        for c in self.conditions:
            lines.append(f"  [{'ok' if c.ok else 'FAIL'}] {c.label}: {c.lhs:.6g} > {c.rhs:.6g} "
                         f"(margin {c.margin:+.6g})")
        return "\n".join(lines)


def check_stability(gains: Gains, m_hat: float, b_hat: float, k_hat: float) -> StabilityReport:
    """The proof's gain conditions for a plant estimate (m_hat, b_hat, k_hat), m* = m_hat - m_eq:

    * (32a) ``k_p > 2 alpha^2 m* / epsilon^2 - k``, (32b) ``k_v > -b`` (u1 of (31) pos. definite);
    * (34a) ``k_p > -k``, (34b) ``k_v > alpha m* / |epsilon| - b`` (w of (33) pos. definite);
    * ``m* > 0``: u1 (31) is positive definite only then (its [e_p_dot + 2 alpha s]^2 term).
    """
    m_hat = real("m_hat", m_hat)
    b_hat = real("b_hat", b_hat)
    k_hat = real("k_hat", k_hat)
    g = gains
    m_star = m_hat - g.m_eq
    rows = [
        ("(32a) k_p > 2 alpha^2 m*/epsilon^2 - k", g.k_p,
         2.0 * g.alpha ** 2 * m_star / g.epsilon ** 2 - k_hat),
        ("(32b) k_v > -b", g.k_v, 0.0 - b_hat),
        ("(34a) k_p > -k", g.k_p, 0.0 - k_hat),
        ("(34b) k_v > alpha m*/|epsilon| - b", g.k_v, g.alpha * m_star / abs(g.epsilon) - b_hat),
        ("m* = m - m_eq > 0", m_star, 0.0),
    ]
    conditions = [Condition(label, lhs, rhs, lhs - rhs, lhs > rhs) for label, lhs, rhs in rows]
    return StabilityReport(all(c.ok for c in conditions), conditions)


def lyapunov(e_p, e_p_dot, sigma_, phi_hat, phi_true, gains: Gains, m, b, k) -> tuple:
    """(u1, u2, u3) of the proof for a state and a true plant (m, b, k), m* = m - m_eq:

    * u1, eq. (31), evaluated in its equal form (28):
      ``u1 = 1/2 m* e_p_dot^2 + alpha (b + k_v) rho(e_p) + 1/2 (k + k_p) e_p^2
      + alpha m* s(e_p) e_p_dot``;
    * u2, eq. (35): ``1/2 dphi^T K dphi``, ``dphi = phi_hat - phi_true``, ``K = diag(1/K_inv)``;
    * u3, eq. (39): ``1/2 m_eq sigma^2``.
    """
    g = gains
    m_star = m - g.m_eq
    u1 = (0.5 * m_star * e_p_dot ** 2 + g.alpha * (b + g.k_v) * rho(e_p, g.epsilon)
          + 0.5 * (k + g.k_p) * e_p ** 2 + g.alpha * m_star * s(e_p, g.epsilon) * e_p_dot)
    u2 = 0.5 * sum((ph - pt) ** 2 / ki for ph, pt, ki in zip(phi_hat, phi_true, g.K_inv))
    u3 = 0.5 * g.m_eq * sigma_ ** 2
    return (u1, u2, u3)
