"""The small statistics of the result tables: Wilson intervals, the exact McNemar test, p-values as printed."""
from __future__ import annotations

import math

import pytest

from roboflow4d.evaluate.stats import format_p, mcnemar_exact, paired_comparison, wilson_interval


def test_wilson_interval_holds_the_rate_and_stays_in_the_unit_interval():
    low, high = wilson_interval(55, 100)
    assert low < 0.55 < high and (round(low, 3), round(high, 3)) == (0.452, 0.644)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_mcnemar_is_the_two_sided_binomial_tail_of_the_discordant_pairs():
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(29, 10) == mcnemar_exact(10, 29) == pytest.approx(
        2 * sum(math.comb(39, i) for i in range(11)) / 2**39)
    assert mcnemar_exact(0, 3) == 0.25
    row = paired_comparison({1: True, 2: True, 3: False}, {1: False, 2: True, 3: True, 4: True})
    assert (row["seeds"], row["only_a"], row["only_b"], row["both"], row["neither"]) == (3, 1, 1, 1, 0)


@pytest.mark.parametrize(("p", "printed"), [(1.0, "p = 1.00"), (0.2437, "p = 0.24"), (0.01, "p = 0.01"),
                                             (0.0034, "p = 0.003"), (0.00099, "p < 0.001"), (0.0, "p < 0.001")])
def test_p_values_print_with_a_digit_that_is_not_zero(p, printed):
    assert format_p(p) == printed
