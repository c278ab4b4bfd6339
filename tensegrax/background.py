"""Work in a background thread while the main thread goes on: compiling on the host while the accelerator
trains or settles (round 1's programs beside D_0 and model 0, the evaluation's beside the final models)."""
from __future__ import annotations

import sys
import threading
import time

import jax


def host_idle() -> bool:
    """Whether the default device leaves the host idle while it computes (an accelerator), so that compiling
    ahead in a thread hides the compiles. On a CPU the thread takes the cores the work itself uses: measured
    on the 2-core box, round 1's programs compiled ahead saved ~1 s of a minute, and the evaluation's cost 7 s in
    one pair of runs (BENCHMARKS, "Compiling ahead")."""
    return jax.default_backend() != "cpu"


#: the interpreter's switch interval [s] while a :class:`Background` runs (Python's default is 5 ms): a thread that
#: traces holds the interpreter lock in pure Python, and the main thread, woken from each wait on the device (a
#: host round wakes a dozen times), waited up to the interval to get it back
SWITCH_S = 5e-4
_running, _saved, _count_lock = [0], [None], threading.Lock()


def _entered() -> None:
    with _count_lock:
        if _running[0] == 0:
            _saved[0] = sys.getswitchinterval()
            sys.setswitchinterval(min(SWITCH_S, _saved[0]))
        _running[0] += 1


def _left() -> None:
    with _count_lock:
        _running[0] -= 1
        if _running[0] == 0:
            sys.setswitchinterval(_saved[0])


class Background:
    """``f(*args)`` run in a daemon thread, started at once or, with ``start=False``, by :meth:`start`. :meth:`join`
    waits for it (starting it first if nothing has) and raises what it raised, in the caller's thread; ``seconds``
    is how long it ran (None until it has ended). While any runs, the interpreter switches threads every
    :data:`SWITCH_S` instead of at its own interval (5 ms by default)."""

    def __init__(self, name: str, f, *args, start: bool = True):
        self.seconds, self._error, self._started, self._lock = None, None, False, threading.Lock()
        self._thread = threading.Thread(target=self._run, args=(f, args), name=f"tensegrax-{name}", daemon=True)
        if start:
            self.start()

    def start(self) -> None:
        """Start the thread; a second call (from any thread) does nothing."""
        with self._lock:
            if not self._started:
                self._started = True
                self._thread.start()

    def _run(self, f, args):
        t0 = time.perf_counter()
        _entered()  # a shorter switch interval while it runs (SWITCH_S)
        try:
            f(*args)
        except BaseException as e:  # noqa: BLE001 - handed to join(), in the caller's thread
            self._error = e
        finally:
            _left()
        self.seconds = time.perf_counter() - t0

    def join(self) -> None:
        self.start()
        self._thread.join()
        if self._error is not None:
            raise self._error


class Group:
    """Several :class:`Background` threads (None entries ignored) started, joined and timed together: ``seconds`` is
    the sum of their times (None until all have ended)."""

    def __init__(self, *parts):
        self.parts = [b for b in parts if b is not None]

    def start(self) -> None:
        for b in self.parts:
            b.start()

    def join(self) -> None:
        for b in self.parts:
            b.join()

    @property
    def seconds(self) -> float | None:
        s = [b.seconds for b in self.parts]
        return None if None in s else sum(s)
