"""Figure checks: the bars the issues set, held against <workdir>/metrics.json.

A check is one line of text, `FIGURE OP BOUND`, where BOUND is a number, another figure
(`pose.nmpjpe.round0 > pose.nmpjpe.round1`: a fall from round to round) or a number times a
figure (`pose.nmpjpe.round1 <= 1.15*pose.nmpjpe.round0`: no worse than a margin allows), and OP
one of >=, <=, >, <, ==. The registry lists them (CHECKS: a failure fails `dlpose metrics --check`;
GOALS: bars not met yet, printed beside them and never failing it). Text rather than lambdas,
so that the bar is printed exactly as it is written.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

from pipeline.errors import DlposeError

OPS = {">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt, "==": operator.eq}


@dataclass(frozen=True)
class Outcome:
    check: str
    passed: bool
    values: str  # the figures it read, "segment.mask_iou = 0.9328", or what is missing


def parse(check: str) -> tuple[str, str, float, str | None]:
    """(figure, op, factor, bound figure): the bound is `factor * bound figure`, or the number
    `factor` alone where the bound figure is None."""
    parts = check.split()
    if len(parts) != 3 or parts[1] not in OPS:
        raise DlposeError(
            f"figure check {check!r}: expected 'FIGURE OP BOUND', OP one of {' '.join(OPS)}"
        )
    left, op, bound = parts
    number = _number(bound)
    if number is not None:
        return left, op, number, None
    factor, star, figure = bound.partition("*")
    if not star:
        return left, op, 1.0, bound
    number = _number(factor)
    if number is None or not figure or not math.isfinite(number):
        raise DlposeError(
            f"figure check {check!r}: a bound NUMBER*FIGURE needs a finite number before the *,"
            f" got {factor!r}"
        )
    return left, op, number, figure


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def evaluate(check: str, figures: dict[str, float]) -> Outcome:
    left, op, factor, right = parse(check)
    names = [left] + ([right] if right is not None else [])
    missing = [name for name in names if name not in figures]
    if missing:
        return Outcome(check, False, "missing: " + ", ".join(missing))
    a = figures[left]
    b = factor * figures[right] if right is not None else factor
    shown = ", ".join(f"{name} = {figures[name]:.6g}" for name in names)
    return Outcome(check, not math.isnan(a) and not math.isnan(b) and OPS[op](a, b), shown)


def report(
    checks: tuple[str, ...], goals: tuple[str, ...], figures: dict[str, float]
) -> tuple[list[str], bool]:
    """One line per check and goal, then a summary; and whether every check passed."""
    lines, failed = [], 0
    for check in checks:
        outcome = evaluate(check, figures)
        failed += not outcome.passed
        lines.append(f"{'pass' if outcome.passed else 'FAIL'}  {check:<50} {outcome.values}")
    met = 0
    for goal in goals:
        outcome = evaluate(goal, figures)
        met += outcome.passed
        state = "met" if outcome.passed else "not met (a goal: not checked)"
        lines.append(f"goal  {goal:<50} {outcome.values}: {state}")
    summary = f"figure check: {len(checks) - failed} of {len(checks)} passed"
    if goals:
        summary += f"; goals: {met} of {len(goals)} met"
    lines.append(summary + (f"; FAILED: {failed}" if failed else ""))
    return lines, failed == 0
