"""Formatting of BENCHMARKS.md: numbers, shares, numbered tables, and the names of the
controllers the report singles out."""

from __future__ import annotations

import math
import os

TUNED_LAW = "tuned law"
TUNED_PID = "tuned PID"
PAPER_LAW = "paper law (Section VI gains)"


def num(v, fmt="{:.3g}"):
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    if isinstance(v, float) and (math.isnan(v) or math.isinf(v)):
        return "inf" if isinstance(v, float) and math.isinf(v) else "n/a"
    return fmt.format(v)


def pct(v):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def numbered_rows(w, head: str, columns: list, fmts: str) -> None:
    """A table of runs numbered from 1: ``head`` names the columns after the number, each of
    ``columns`` a list of values, formatted by the ``|``-separated ``fmts``."""
    fmt = fmts.split("|")
    w(f"| {head} |")
    w("|---" * (len(fmt) + 1) + "|")
    for i, row in enumerate(zip(*columns), 1):
        w(f"| {i} | " + " | ".join(f.format(v) for f, v in zip(fmt, row)) + " |")


def rel(path: str, md_path: str) -> str:
    """``path`` relative to the folder of ``md_path`` (a link in the Markdown)."""
    return os.path.relpath(path, os.path.dirname(os.path.abspath(md_path)))
