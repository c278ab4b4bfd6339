"""Work in a background thread while the main thread goes on: compiling on the host while the accelerator
trains or settles (round 1's programs beside D_0 and model 0, the evaluation's beside the final models)."""
from __future__ import annotations

import threading
import time

import jax


def host_idle() -> bool:
    """Whether the default device leaves the host idle while it computes (an accelerator), so that compiling
    ahead in a thread hides the compiles. On a CPU the thread takes the cores the work itself uses: measured
    on the 2-core box, round 1's programs compiled ahead saved ~1 s of a minute, and the evaluation's cost 7 s in
    one pair of runs (BENCHMARKS, "Compiling ahead")."""
    return jax.default_backend() != "cpu"


class Background:
    """``f(*args)`` run in a daemon thread, started at once or, with ``start=False``, by :meth:`start`. :meth:`join`
    waits for it (starting it first if nothing has) and raises what it raised, in the caller's thread; ``seconds``
    is how long it ran (None until it has ended)."""

    def __init__(self, name: str, f, *args, start: bool = True):
        self.seconds, self._error, self._started = None, None, False
        self._thread = threading.Thread(target=self._run, args=(f, args), name=f"tensegrax-{name}", daemon=True)
        if start:
            self.start()

    def start(self) -> None:
        """Start the thread; a second call does nothing."""
        if not self._started:
            self._started = True
            self._thread.start()

    def _run(self, f, args):
        t0 = time.perf_counter()
        try:
            f(*args)
        except BaseException as e:  # noqa: BLE001 - handed to join(), in the caller's thread
            self._error = e
        self.seconds = time.perf_counter() - t0

    def join(self) -> None:
        self.start()
        self._thread.join()
        if self._error is not None:
            raise self._error
