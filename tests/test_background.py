"""Background threads: started once, their errors raised in the caller, a short switch interval while they run."""
import sys
import threading

import pytest

from tensegrax import background
from tensegrax.background import Background


def test_join_raises_in_the_caller_and_a_start_from_two_threads_starts_once():
    calls = []
    b = Background("count", calls.append, 1, start=False)
    starters = [threading.Thread(target=b.start) for _ in range(8)]
    for t in starters:
        t.start()
    for t in starters:
        t.join()
    b.join()
    assert calls == [1] and b.seconds is not None

    def fail():
        raise RuntimeError("no memory for the program")

    with pytest.raises(RuntimeError, match="no memory"):
        Background("fail", fail).join()


def test_the_switch_interval_is_short_while_any_background_runs_and_restored_after():
    """While a thread traces (pure Python, holding the interpreter lock), the main thread woken from a device wait
    gets the lock back within SWITCH_S, not Python's 5 ms; the interval the process had comes back after the last."""
    before = sys.getswitchinterval()
    first, second, seen = threading.Event(), threading.Event(), []
    a = Background("a", lambda: (seen.append(sys.getswitchinterval()), first.wait(10)))
    b = Background("b", lambda: (seen.append(sys.getswitchinterval()), second.wait(10)))
    while len(seen) < 2:
        pass
    assert seen == [background.SWITCH_S] * 2 and sys.getswitchinterval() == background.SWITCH_S
    first.set()
    a.join()
    assert sys.getswitchinterval() == background.SWITCH_S  # b still runs
    second.set()
    b.join()
    assert sys.getswitchinterval() == before


def test_a_group_starts_joins_and_times_its_threads_and_ignores_none():
    calls = []
    a = Background("a", calls.append, "a", start=False)
    b = Background("b", calls.append, "b", start=False)
    g = background.Group(a, None, b)
    assert g.seconds is None and calls == []
    g.start()
    g.join()
    assert sorted(calls) == ["a", "b"] and g.seconds == a.seconds + b.seconds
    assert background.Group(None).seconds == 0
