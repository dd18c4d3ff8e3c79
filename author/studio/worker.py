"""Background work for the studio: a thread that always runs the newest job, never a backlog.

viser runs GUI callbacks on a thread pool; a callback must return at once. Anything slow (a simulation,
a push to a rig, a fit) is handed to a `LatestWorker`: a job submitted while an older one still waits
replaces it (a dragged slider asks for many simulations; only the newest matters), and the job running
now finishes undisturbed. Results are delivered by the job itself, which checks they are not stale.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger(__name__)

J = TypeVar("J")


class LatestWorker(Generic[J]):
    """One daemon thread running `fn(job)` for the newest submitted job.

    **Arguments:**

    - `name`: thread name (shows in logs).
    - `fn`: the work; runs on the worker thread.
    - `on_error`: called with the exception when `fn` raises (on the worker thread); the worker goes on.
    - `debounce_s`: after taking a job, wait this long for a newer one before starting. 0 starts at once:
      coalescing alone already drops the jobs submitted while one runs; a small value (0.02 s) also
      skips the intermediate values of a slider drag that arrive faster than that.
    """

    def __init__(
        self,
        name: str,
        fn: Callable[[J], None],
        on_error: Callable[[BaseException], None] | None = None,
        debounce_s: float = 0.0,
    ):
        self._fn = fn
        self._on_error = on_error
        self._debounce_s = debounce_s
        self._cond = threading.Condition()
        self._pending: J | None = None
        self._has_pending = False
        self._running = False
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: J) -> None:
        """Queue `job`, replacing a job that has not started yet."""
        with self._cond:
            self._pending = job
            self._has_pending = True
            self._cond.notify_all()

    @property
    def pending(self) -> bool:
        """A job waits to start."""
        with self._cond:
            return self._has_pending

    @property
    def busy(self) -> bool:
        """A job is running or waiting."""
        with self._cond:
            return self._running or self._has_pending

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until no job runs or waits; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not (self._running or self._has_pending), timeout_s)

    def close(self, timeout_s: float = 2.0) -> None:
        """Drop a waiting job and stop after the running one (waits at most `timeout_s`)."""
        with self._cond:
            self._stop = True
            self._has_pending = False
            self._pending = None
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    def _take(self) -> tuple[bool, J | None]:
        with self._cond:
            self._cond.wait_for(lambda: self._has_pending or self._stop)
            if self._stop:
                return False, None
            if self._debounce_s > 0:
                # Newer jobs keep replacing the pending one during the quiet period.
                self._cond.wait(self._debounce_s)
                if self._stop:
                    return False, None
            job, self._pending, self._has_pending = self._pending, None, False
            self._running = True
            return True, job

    def _loop(self) -> None:
        while True:
            ok, job = self._take()
            if not ok:
                return
            try:
                self._fn(job)  # type: ignore[arg-type]
            # The top level of a service thread, like the CLI's: an unexpected error is logged with its
            # traceback and shown to the user, and the worker stays alive for the next job.
            except Exception as e:
                log.exception("%s: job failed", self._thread.name)
                if self._on_error is not None:
                    self._on_error(e)
            finally:
                with self._cond:
                    self._running = False
                    self._cond.notify_all()
