"""bench/batch.py's accounting of a batch's time (the workers' idle shares from Dask's task stream)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def bench():
    path = Path(__file__).resolve().parents[2] / "bench" / "batch.py"
    spec = importlib.util.spec_from_file_location("bench_batch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _task(worker, start, stop, extra=()):
    return {"worker": worker, "startstops": [*extra, {"action": "compute", "start": start, "stop": stop}]}


def test_idle_shares_of_a_batch(bench):
    # t0 0, t1 10, two workers: a fits 1-3 and 4-9, b fits 2-8; the last fit ends at 9. By hand, of 2 x 10 s:
    # before the first fit 1 + 2 s, between fits 1 s (a: 3-4), tail 1 s (b: 8-9), after the last fit 2 x 1 s
    stream = [_task("a", 1, 3, [{"action": "transfer", "start": 0.5, "stop": 1}]), _task("b", 2, 8), _task("a", 4, 9)]
    got = bench._timeline(stream, 0.0, 10.0, 2)
    assert got == pytest.approx({"before_first": 15.0, "between": 5.0, "tail": 5.0, "after_last": 10.0})
    # a third worker that got no task idled the whole time until the last fit (9 s before its first, none)
    three = bench._timeline(stream, 0.0, 10.0, 3)
    assert three == pytest.approx({"before_first": 100 * 12 / 30, "between": 100 * 1 / 30, "tail": 100 * 1 / 30,
                                   "after_last": 100 * 3 / 30})
    assert bench._timeline([], 0.0, 10.0, 2) == {}


def test_thread_cpu_tells_the_main_thread_from_dask_task_threads(bench):
    import threading
    import time

    busy, done = threading.Event(), threading.Event()

    def task():
        t = time.thread_time()
        while time.thread_time() - t < 0.05:  # 50 ms of CPU on this thread
            pass
        busy.set()
        done.wait(10)

    th = threading.Thread(target=task, name="ThreadPoolExecutor-Dask-Default-Threads-1-0")
    th.start()
    busy.wait(10)
    try:
        got = bench._threads_cpu()
    finally:
        done.set()
        th.join()
    assert 0.05 <= got["task"] < 0.5 and got["main"] > 0 and got["all"] >= got["main"] + got["task"] - 1e-3
