"""One worker pool for the fits of every lab on a server, so that many students pressing Fit at
once queue instead of thrashing the machine's cores; each lab can ask how many fits are ahead of
its own.

The queue is fair: each lab (``owner``) has its own, the next job to start is taken from the
labs in turn, and a lab runs one job at a time, so one lab's queued jobs never hold another's and,
with two workers (the server's default), neither does its running one. On a server the jobs run in worker
processes (``processes=True``): each in a fresh process with a memory limit and a time limit,
killed when it passes either or when its lab cancels it; a lab's progress callback is called
here, from what the process reports. Without processes (a lab on its own, the tests) they run on
threads.
"""

from __future__ import annotations

import collections
import concurrent.futures
import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

#: Imported once by the process the workers fork from (not by every fit).
PRELOAD = ("numpy", "scipy.optimize", "projkin.estimation.calibration", "projkin.metric", "app.fit_pool")
#: A fit in a worker process may take this long (s) before it is stopped.
FIT_TIMEOUT_S = 120.0
#: Address space of a fit's worker process at most (bytes): a fit of the lab's caps needs < 1 GB.
FIT_MEMORY_BYTES = 4 * 2**30


@dataclass(eq=False)
class _Job:
    fn: Callable[..., Any]
    args: tuple
    kwargs: dict
    owner: object
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)
    process: Any = None  # the worker process, while it runs in one
    cancelled: bool = False  # its lab cancelled it while it ran


class _Progress:
    """Stands in for a job's ``progress`` callback in the worker process: sends each report."""

    def __init__(self, conn) -> None:
        self.conn = conn

    def __call__(self, stage, fraction) -> None:
        try:
            self.conn.send(("progress", (stage, fraction)))
        except (OSError, ValueError):  # the pool went away: the job is being stopped
            pass


def _work(conn, fn, args, kwargs, memory_bytes) -> None:
    """A worker process: limit the memory, run the job, send its result (or its error)."""
    if memory_bytes is not None:
        try:
            import resource

            resource.setrlimit(resource.RLIMIT_AS, (int(memory_bytes), int(memory_bytes)))
        except (ImportError, ValueError, OSError):  # no such limit here: the time limit still holds
            pass
    if kwargs.pop("_progress", False):
        kwargs["progress"] = _Progress(conn)
    try:
        result = fn(*args, **kwargs)
    except MemoryError:
        conn.send(("error", MemoryError(f"the fit passed its memory limit of {memory_bytes / 2**30:.1f} GB")))
    except BaseException as e:
        try:
            conn.send(("error", e))
        except Exception:  # an exception that does not pickle
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))
    else:
        conn.send(("ok", result))
    conn.close()


class FitPool:
    """A bounded pool that knows its queue, fair between owners.

    Args:
        workers: jobs (fits, metric upgrades) run at the same time, ≥ 1.
        processes: run each job in a worker process (its arguments, result and the ``progress``
            reports are pickled); False: on threads.
        timeout_s: a job in a worker process running longer is stopped (its future raises
            ``TimeoutError``); None: no limit.
        memory_bytes: address space of a worker process at most (``MemoryError``); None: none.
    """

    def __init__(
        self,
        workers: int = 1,
        *,
        processes: bool = False,
        timeout_s: float | None = FIT_TIMEOUT_S,
        memory_bytes: int | None = FIT_MEMORY_BYTES,
    ) -> None:
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if timeout_s is not None and not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.workers = int(workers)
        self.processes = bool(processes)
        self.timeout_s = timeout_s
        self.memory_bytes = memory_bytes
        self._lock = threading.Lock()
        self._queues: dict[object, collections.deque[_Job]] = {}
        self._turn: collections.deque[object] = collections.deque()  # owners, next first
        self._jobs: dict[concurrent.futures.Future, _Job] = {}
        self._running: set[_Job] = set()
        self._closed = False
        # forkserver: a clean process forks the workers (forking this one, with its threads and
        # event loop, is unsafe); the fit's modules are imported there once.
        self._ctx = multiprocessing.get_context("forkserver") if self.processes else None
        if self._ctx is not None:
            self._ctx.set_forkserver_preload(list(PRELOAD))

    # --- Submitting --------------------------------------------------------------------------

    def submit(self, fn: Callable[..., Any], *args, **kwargs) -> concurrent.futures.Future:
        """Queue ``fn(*args, **kwargs)`` (owner None); its future."""
        return self.submit_for(None, fn, *args, **kwargs)

    def submit_for(self, owner: object, fn: Callable[..., Any], *args, **kwargs) -> concurrent.futures.Future:
        """Queue a job of ``owner`` (a lab): owners take turns, each one's jobs in order."""
        job = _Job(fn, args, kwargs, owner)
        with self._lock:
            if self._closed:
                raise RuntimeError("the fit pool is shut down")
            if owner not in self._queues:
                self._queues[owner] = collections.deque()
                self._turn.append(owner)
            self._queues[owner].append(job)
            self._jobs[job.future] = job
        job.future.add_done_callback(self._forget)
        self._dispatch()
        return job.future

    def for_owner(self, owner: object) -> OwnedPool:
        """The pool as one lab sees it (its jobs queued as ``owner``'s)."""
        return OwnedPool(self, owner)

    def cancel(self, fut: concurrent.futures.Future) -> bool:
        """Drop a job: a queued one never runs; a running one in a worker process is killed
        (on a thread it finishes in the background, its result dropped). True when dropped."""
        if fut.cancel():
            return True
        with self._lock:
            job = self._jobs.get(fut)
            if job is None or job not in self._running:
                return False
            job.cancelled = True
            process = job.process
        if process is not None:
            process.kill()
        return True

    # --- The queue ---------------------------------------------------------------------------

    def _forget(self, fut: concurrent.futures.Future) -> None:
        with self._lock:
            job = self._jobs.pop(fut, None)
            if job is not None:
                q = self._queues.get(job.owner)
                if q is not None and job in q:
                    q.remove(job)
        self._dispatch()

    def _next(self) -> _Job | None:
        """The next job to start (lock held): the first of the next owner in turn that has one
        and none running — a lab runs one job at a time, so with two workers one lab's long fit
        never holds another lab's (jobs without an owner are not limited)."""
        busy = {j.owner for j in self._running if j.owner is not None}
        for _ in range(len(self._turn)):
            if not self._turn:
                return None
            owner = self._turn[0]
            self._turn.rotate(-1)
            if owner in busy:
                continue
            q = self._queues[owner]
            while q:
                job = q.popleft()
                if job.future.set_running_or_notify_cancel():
                    return job
            del self._queues[owner]  # nothing queued: it rejoins at the back when it submits
            self._turn.remove(owner)
        return None

    def _dispatch(self) -> None:
        while True:
            with self._lock:
                if self._closed or len(self._running) >= self.workers:
                    return
                job = self._next()
                if job is None:
                    return
                self._running.add(job)
            threading.Thread(target=self._run, args=(job,), name="fit", daemon=True).start()

    def _run(self, job: _Job) -> None:
        try:
            if self.processes:
                self._run_process(job)
            else:
                try:
                    job.future.set_result(job.fn(*job.args, **job.kwargs))
                except BaseException as e:
                    job.future.set_exception(e)
        finally:
            with self._lock:
                self._running.discard(job)
            self._dispatch()

    def _run_process(self, job: _Job) -> None:
        assert self._ctx is not None  # processes=True
        kwargs = dict(job.kwargs)
        progress = kwargs.pop("progress", None)
        if progress is not None:
            kwargs["_progress"] = True
        parent, child = self._ctx.Pipe(duplex=False)
        process = self._ctx.Process(
            target=_work, args=(child, job.fn, job.args, kwargs, self.memory_bytes), daemon=True, name="fit-worker"
        )
        try:
            process.start()
        except Exception as e:
            job.future.set_exception(e)
            return
        with self._lock:
            job.process = process  # cancel() kills it from now on (before: the loop sees `cancelled`)
        child.close()
        deadline = None if self.timeout_s is None else time.monotonic() + self.timeout_s
        outcome: tuple[str, Any] | None = None
        try:
            while outcome is None:
                wait = 0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic()))
                if parent.poll(wait):
                    try:
                        kind, value = parent.recv()
                    except (EOFError, OSError):  # it died (killed: cancelled, or out of memory)
                        break
                    if kind == "progress":
                        if progress is not None:
                            progress(*value)
                        continue
                    outcome = (kind, value)
                elif job.cancelled or not process.is_alive() and not parent.poll():
                    break
                elif deadline is not None and time.monotonic() >= deadline:
                    outcome = ("error", TimeoutError(f"the fit passed its time limit of {self.timeout_s:.0f} s"))
        finally:
            process.kill()
            process.join(timeout=5)
            parent.close()
        if outcome is None:
            why = "cancelled" if job.cancelled else f"its worker process died (exit code {process.exitcode})"
            job.future.set_exception(RuntimeError(f"the fit stopped: {why}"))
        elif outcome[0] == "ok":
            job.future.set_result(outcome[1])
        else:
            job.future.set_exception(outcome[1])

    # --- What the labs ask -------------------------------------------------------------------

    def ahead(self, fut: concurrent.futures.Future) -> int | None:
        """Jobs that start or finish before ``fut`` starts (running ones included, the other
        owners' taking turns with its own); None once it runs."""
        with self._lock:
            job = self._jobs.get(fut)
            q = self._queues.get(job.owner) if job is not None else None
            if job is None or q is None or job not in q:
                return None
            k = q.index(job)
            others = sum(min(len(oq), k + 1) for o, oq in self._queues.items() if o is not job.owner)
            return len(self._running) + k + others

    @property
    def queued(self) -> int:
        with self._lock:
            return sum(len(q) for q in self._queues.values())

    def shutdown(self) -> None:
        with self._lock:
            self._closed = True
            queued = [j for q in self._queues.values() for j in q]
            running = list(self._running)
        for job in queued:
            job.future.cancel()
        for job in running:
            job.cancelled = True
            if job.process is not None:
                job.process.kill()


class OwnedPool:
    """One lab's view of a shared :class:`FitPool`: the same calls, its jobs queued as its own."""

    def __init__(self, pool: FitPool, owner: object) -> None:
        self.pool = pool
        self.owner = owner

    def submit(self, fn: Callable[..., Any], *args, **kwargs) -> concurrent.futures.Future:
        return self.pool.submit_for(self.owner, fn, *args, **kwargs)

    def cancel(self, fut: concurrent.futures.Future) -> bool:
        return self.pool.cancel(fut)

    def ahead(self, fut: concurrent.futures.Future) -> int | None:
        return self.pool.ahead(fut)

    @property
    def queued(self) -> int:
        return self.pool.queued

    def shutdown(self) -> None:
        """The shared pool outlives its labs: nothing to do."""
