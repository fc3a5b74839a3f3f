"""One worker pool for the fits of every lab on a server, so that many students pressing Fit at
once queue instead of thrashing the machine's cores; each lab can ask how many fits are ahead of
its own."""

from __future__ import annotations

import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any


class FitPool:
    """A bounded thread pool that knows its queue.

    Args:
        workers: jobs (fits, metric upgrades) run at the same time, ≥ 1.
    """

    def __init__(self, workers: int = 1) -> None:
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="fit")
        self._lock = threading.Lock()
        self._waiting: list[concurrent.futures.Future] = []  # submitted, not started, in order
        self._running = 0

    def submit(self, fn: Callable[..., Any], *args, **kwargs) -> concurrent.futures.Future:
        box: list[concurrent.futures.Future] = []

        def run():
            with self._lock:
                if box and box[0] in self._waiting:
                    self._waiting.remove(box[0])
                self._running += 1
            try:
                return fn(*args, **kwargs)
            finally:
                with self._lock:
                    self._running -= 1

        with self._lock:  # held: `run` cannot leave the queue before the future is listed
            fut = self._executor.submit(run)
            box.append(fut)
            self._waiting.append(fut)
        fut.add_done_callback(self._forget)  # cancelled jobs leave the queue too
        return fut

    def _forget(self, fut: concurrent.futures.Future) -> None:
        with self._lock:
            if fut in self._waiting:
                self._waiting.remove(fut)

    def ahead(self, fut: concurrent.futures.Future) -> int | None:
        """Jobs that start or finish before ``fut`` starts (running ones included); None once
        it runs."""
        with self._lock:
            if fut not in self._waiting:
                return None
            return self._waiting.index(fut) + self._running

    @property
    def queued(self) -> int:
        with self._lock:
            return len(self._waiting)

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
