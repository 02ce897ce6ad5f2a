"""Figure checks: a bound is a number, a figure, or a number times a figure (a margin)."""

import pytest

from pipeline.checks import evaluate, parse
from pipeline.errors import DlposeError

FIGURES = {"pose.round0": 0.0080, "pose.round1": 0.0088, "pose.round2": 0.0095}


def test_a_margin_bound_is_the_factor_times_the_figure():
    # round 1 is 10 % worse than round 0: within a 15 % margin, outside a 5 % one
    assert evaluate("pose.round1 <= 1.15*pose.round0", FIGURES).passed
    assert not evaluate("pose.round1 <= 1.05*pose.round0", FIGURES).passed
    shown = evaluate("pose.round1 <= 1.15*pose.round0", FIGURES).values
    assert shown == "pose.round1 = 0.0088, pose.round0 = 0.008"


def test_number_and_figure_bounds_as_before():
    assert evaluate("pose.round0 < pose.round1", FIGURES).passed
    assert not evaluate("pose.round2 < 0.0090", FIGURES).passed
    assert parse("pose.round2 < 0.0090") == ("pose.round2", "<", 0.009, None)


def test_a_missing_figure_fails_and_is_named():
    outcome = evaluate("pose.round1 <= 1.15*pose.round9", FIGURES)
    assert not outcome.passed and outcome.values == "missing: pose.round9"


@pytest.mark.parametrize("bound", ["x*pose.round0", "inf*pose.round0", "1.1*"])
def test_a_margin_without_a_finite_factor_or_a_figure_is_refused(bound):
    with pytest.raises(DlposeError, match="needs a finite number before the"):
        parse(f"pose.round1 <= {bound}")
