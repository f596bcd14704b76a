import threading
import time

from companion.pipeline import LatencyStats, LatestSlot, RateLimiter, StageThread


def test_latest_slot_keeps_only_newest_and_counts_drops():
    slot: LatestSlot[int] = LatestSlot("x")
    slot.put(1)
    slot.put(2)
    slot.put(3)
    assert slot.get(timeout_s=0.1) == 3
    assert slot.dropped == 2
    assert slot.get(timeout_s=0.01) is None  # nothing newer than the last read
    assert slot.peek() == 3


def test_latest_slot_get_wakes_on_put_from_another_thread():
    slot: LatestSlot[str] = LatestSlot("x")
    threading.Timer(0.05, slot.put, args=("hello",)).start()
    t0 = time.monotonic()
    assert slot.get(timeout_s=2.0) == "hello"
    assert time.monotonic() - t0 < 1.0


def test_latest_slot_close_releases_waiters():
    slot: LatestSlot[int] = LatestSlot("x")
    threading.Timer(0.05, slot.close).start()
    assert slot.get(timeout_s=2.0) is None


def test_stage_thread_survives_exceptions_and_records_durations():
    stop = threading.Event()
    stats = LatencyStats()
    calls = {"n": 0}

    def step():
        calls["n"] += 1
        if calls["n"] % 2:
            raise ValueError("bad input")
        time.sleep(0.002)  # waiting for input: not counted
        with stats.timed("s"):
            time.sleep(0.001)
        if calls["n"] >= 10:
            stop.set()

    th = StageThread("s", step, stop)
    th.start()
    th.join(timeout=5)
    assert not th.is_alive()
    assert th.errors == 5
    s = stats.summary()["s"]
    assert s["n"] == 5 and s["p50"] >= 1.0


def test_rate_limiter_paces_calls():
    stop = threading.Event()
    rl = RateLimiter(100.0, stop)
    t0 = time.monotonic()
    for _ in range(10):
        rl.wait()
    assert 0.07 < time.monotonic() - t0 < 0.5


def test_news_or_tick_wakes_on_news_at_once_and_ticks_without_it():
    import threading
    import time

    from companion.pipeline import LatestSlot, NewsOrTick

    slot: LatestSlot[int] = LatestSlot("x")
    stop = threading.Event()
    waiter = NewsOrTick(slot, rate_hz=5.0, stop=stop)  # 200 ms tick
    threading.Timer(0.03, slot.put, args=(1,)).start()
    t0 = time.monotonic()
    assert waiter.wait()
    assert time.monotonic() - t0 < 0.15, "woke on the news, not on the tick"
    t0 = time.monotonic()
    assert waiter.wait()  # nothing new: the tick
    assert 0.1 < time.monotonic() - t0 < 0.5
    stop.set()
    assert not waiter.wait()
