"""Thread counts that give way to other processes: bounded, restored, and off on request."""

from __future__ import annotations

import numba
import pytest

from occtoolbox.core import threads


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
@pytest.mark.parametrize("others, expected", [(0, 2), (1, 1), (5, 1), (None, 2)])
def test_threads_follow_the_free_cores(monkeypatch, others, expected):
    monkeypatch.setattr(threads, "others_running", lambda: others)
    before = numba.get_num_threads()
    numba.set_num_threads(2)
    try:
        with threads.adaptive_threads() as adapt:
            assert adapt() == expected == numba.get_num_threads()
        assert numba.get_num_threads() == 2  # restored on exit
    finally:
        numba.set_num_threads(before)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_a_lower_count_set_by_the_user_is_a_ceiling_and_the_switch_works(monkeypatch):
    monkeypatch.setattr(threads, "others_running", lambda: 0)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        with threads.adaptive_threads() as adapt:
            assert adapt() == 1
        numba.set_num_threads(2)
        monkeypatch.setattr(threads, "others_running", lambda: 1)
        monkeypatch.setenv(threads.ENV, "0")
        with threads.adaptive_threads() as adapt:
            assert adapt() == 2
    finally:
        numba.set_num_threads(before)


def test_reading_the_machine_load():
    others = threads.others_running()
    assert others is None or others >= 0
