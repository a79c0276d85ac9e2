"""The signal handlers `hil run`, `hil bench` and `hil control` install
(hil.procs.install_stop_handlers)."""
import os
import signal
import threading

from hil.procs import install_stop_handlers


def test_sigterm_sets_stop_and_sigusr1_sets_rearm():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    stop, rearm = threading.Event(), threading.Event()
    try:
        install_stop_handlers(stop, rearm=rearm)
        os.kill(os.getpid(), signal.SIGUSR1)
        assert rearm.wait(2.0) and not stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(2.0)
        stop.clear()
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.wait(2.0)
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def test_stop_handlers_put_the_previous_handlers_back():
    """A `hil run` called from Python (run_hil) must leave Ctrl-C as it found it."""
    from hil.procs import stop_handlers

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with stop_handlers() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(2.0)
        assert signal.getsignal(signal.SIGINT) is not before[signal.SIGINT]
    assert {s: signal.getsignal(s) for s in before} == before
