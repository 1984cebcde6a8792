"""Confidence intervals and tests for success rates measured on seeded episodes."""
from __future__ import annotations

import math

Z95 = 1.959964


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (fractions in [0, 1])."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: under 'no difference' each discordant episode is
    equally likely to favour either policy (binomial(only_a + only_b, 1/2))."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def paired_delta_interval(only_a: int, only_b: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Normal-approximation 95% interval of the paired difference in success rate (b - a),
    from the discordant counts (``only_a``: episodes only policy a passed), clipped to [-1, 1]: the
    approximation runs past it when nearly every episode disagrees."""
    d = (only_b - only_a) / n
    var = ((only_a + only_b) / n - d * d) / n
    h = z * math.sqrt(max(var, 0.0))
    return (max(-1.0, d - h), min(1.0, d + h))
