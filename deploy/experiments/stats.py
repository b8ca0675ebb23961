"""Confidence intervals for every experiment: the mean and a Student t interval half-width.

scipy is not a dependency, so the t quantile is computed here: the two-sided mass P(|T| < t) of
Student's t with an integer number of degrees of freedom has a closed form (Abramowitz and Stegun
26.7.3-4), monotonic in theta = atan(t / sqrt(dof)), which bisection inverts.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence


def _two_sided_mass(theta: float, dof: int) -> float:
    """P(|T| < sqrt(dof) tan(theta)) for Student's t with `dof` >= 1 degrees of freedom."""
    c = math.cos(theta) ** 2
    term = total = 1.0
    if dof % 2:  # odd: 2/pi (theta + sin cos (1 + 2/3 c + 2*4/(3*5) c^2 + ...)), (dof-3)/2 terms
        for k in range(1, (dof - 1) // 2):
            term *= c * (2 * k) / (2 * k + 1)
            total += term
        tail = math.sin(theta) * math.cos(theta) * total if dof > 1 else 0.0
        return 2 / math.pi * (theta + tail)
    for k in range(1, dof // 2):  # even: sin (1 + 1/2 c + 1*3/(2*4) c^2 + ...), (dof-2)/2 terms
        term *= c * (2 * k - 1) / (2 * k)
        total += term
    return math.sin(theta) * total


def t_quantile(dof: int, confidence: float = 0.95) -> float:
    """The t with P(|T| < t) = `confidence` for Student's t with `dof` degrees of freedom
    (12.706 for dof 1, 2.228 for dof 10, towards 1.960 as dof grows, at 95%); NaN for dof < 1."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if dof < 1:
        return float("nan")
    lo, hi = 0.0, math.pi / 2
    for _ in range(60):  # each halves the bracket: far below float resolution at the end
        mid = (lo + hi) / 2
        if _two_sided_mass(mid, dof) < confidence:
            lo = mid
        else:
            hi = mid
    return math.sqrt(dof) * math.tan((lo + hi) / 2)


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """The mean of `values` and the half-width of its Student t confidence interval (NaN for
    fewer than two values, whose spread is unknown)."""
    mean = statistics.fmean(values)
    n = len(values)
    if n < 2:
        return mean, float("nan")
    return mean, t_quantile(n - 1, confidence) * statistics.stdev(values) / math.sqrt(n)
