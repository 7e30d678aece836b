"""tools.window_count: what it counts must be the node's latency window and nothing else."""

from __future__ import annotations

import itertools

import pytest

from controller.law.mpc import TubeMpc
from tools import window_count


def test_the_counted_run_drives_the_node_engaged_and_enters_starmap_once_per_window(
        monkeypatch):
    entered = []
    real = itertools.starmap

    def counting_starmap(function, iterable):
        entered.append(function)
        return real(function, iterable)

    monkeypatch.setattr(window_count.itertools, "starmap", counting_starmap)
    window_count._inner(windows=4, warm_up=30, piece=None)  # raises unless the node is ACTIVE
    assert len(entered) == 4


def test_a_piece_is_counted_within_the_windows_only_and_put_back(monkeypatch):
    solve = TubeMpc.solve
    calls = []
    real = itertools.starmap
    monkeypatch.setattr(window_count.itertools, "starmap",
                        lambda f, it: (calls.append(f), real(f, it))[1])
    window_count._inner(windows=3, warm_up=30, piece="controller.law.mpc:TubeMpc.solve")
    assert len(calls) == 3 and TubeMpc.solve is solve


@pytest.mark.parametrize("argv", [["--windows", "0"], ["--warm-up", "-1"]])
def test_bad_counts_are_refused(argv):
    with pytest.raises(SystemExit):
        window_count.main(argv)


def test_without_valgrind_it_says_so(monkeypatch):
    monkeypatch.setattr(window_count.shutil, "which", lambda _name: None)
    with pytest.raises(RuntimeError, match="valgrind"):
        window_count.count(windows=1)
