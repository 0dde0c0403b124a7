"""Small statistics for success rates: Wilson score intervals and the exact McNemar test on paired trials."""

from __future__ import annotations

import math


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); (0, 1) without trials."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pairs: trials (same seed) that only arm A solved
    and that only arm B solved. 1.0 when there are none."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def format_p(p_value: float) -> str:
    """A p-value for a table: two decimals, or one significant digit below 0.01 ("p = 0.003"; "p < 0.001")."""
    if p_value < 0.001:
        return "p < 0.001"
    return f"p = {p_value:.2f}" if p_value >= 0.01 else f"p = {p_value:.1g}"


def paired_comparison(a: dict[int, bool], b: dict[int, bool]) -> dict:
    """Per-seed comparison of two arms' successes on the seeds both ran."""
    seeds = sorted(set(a) & set(b))
    only_a = sum(a[s] and not b[s] for s in seeds)
    only_b = sum(b[s] and not a[s] for s in seeds)
    return {"seeds": len(seeds), "both": sum(a[s] and b[s] for s in seeds), "only_a": only_a, "only_b": only_b,
            "neither": sum(not a[s] and not b[s] for s in seeds), "p_value": mcnemar_exact(only_a, only_b)}


def paired_difference_interval(only_a: int, only_b: int, pairs: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% (Wald) interval of B's success rate minus A's on ``pairs`` paired trials, from the discordant
    counts; (-1, 1) without pairs."""
    if pairs == 0:
        return -1.0, 1.0
    d = (only_b - only_a) / pairs
    half = z * math.sqrt(max((only_a + only_b) / pairs - d * d, 0.0) / pairs)
    return max(-1.0, d - half), min(1.0, d + half)
