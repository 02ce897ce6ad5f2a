"""The thread cap every job and training stage honours (pipeline/device.py)."""

from __future__ import annotations

import pytest

from pipeline.device import THREADS_ENV, capped_threads


@pytest.mark.parametrize(
    ("value", "wanted"), [(None, 2), ("1", 1), ("8", 2), ("0", 2), ("two", 2), ("", 2)]
)
def test_the_cap_lowers_the_engine_s_threads_and_ignores_what_is_not_a_count(
    monkeypatch, value, wanted
):
    if value is None:
        monkeypatch.delenv(THREADS_ENV, raising=False)
    else:
        monkeypatch.setenv(THREADS_ENV, value)
    assert capped_threads(2) == wanted


def test_a_job_gets_at_least_one_thread(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert capped_threads(0) == 1
