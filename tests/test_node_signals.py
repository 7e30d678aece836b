"""SIGINT/SIGTERM stop a node's loop (dbc.node_signals, shared by the controller and the plant)."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from dbc.node_signals import stop_on_signals


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_sets_stop_and_the_old_handler_comes_back(signum: int) -> None:
    before = signal.getsignal(signum)
    stop = threading.Event()
    with stop_on_signals(stop):
        os.kill(os.getpid(), signum)
        assert stop.wait(2.0)
    assert signal.getsignal(signum) is before


def test_outside_the_main_thread_no_handler_is_installed() -> None:
    before = signal.getsignal(signal.SIGTERM)
    seen = []

    def body() -> None:
        with stop_on_signals(threading.Event()):
            seen.append(signal.getsignal(signal.SIGTERM))

    t = threading.Thread(target=body)
    t.start()
    t.join(5.0)
    assert seen == [before]


def test_both_nodes_use_the_one_helper() -> None:
    from controller.node import run
    from plant_emulator import shells

    assert run.stop_on_signals is stop_on_signals
    assert shells.stop_on_signals is stop_on_signals
