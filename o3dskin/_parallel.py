"""Independent pieces of work on both cores: the calling process and one forked copy of it.

The registration steps are many small numpy operations; two Python threads running them hold each other back on
the GIL (about 1.2x on two cores, measured), two processes do not (about 2x). A forked child inherits every
closure and array of the parent, so nothing is pickled but the results. Where a fork is not safe or not
possible (not Linux, other Python threads running, already inside a child, ``O3DSKIN_FORK=0``) the same work runs
on threads instead: the same results, only slower.
"""
from __future__ import annotations

import os
import pickle
import signal
import sys
import threading
import traceback
from typing import Callable, Sequence

_IN_CHILD = False
_POOL_PREFIX = "o3dskin-"  # our own idle pool threads (holding no lock) do not stop a fork


def fork_allowed() -> bool:
    """Whether :func:`fork_map` forks here (else it runs threads)."""
    if _IN_CHILD or not sys.platform.startswith("linux") or not hasattr(os, "fork"):
        return False
    if os.environ.get("O3DSKIN_FORK", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    me = threading.current_thread()
    # a fork copies only the calling thread: another thread holding a lock (logging, an import, I/O) would leave it
    # locked forever in the child
    return all(t is me or t.name.startswith(_POOL_PREFIX) for t in threading.enumerate())


def call(f: Callable):
    """``f()``: for :func:`fork_map` over a list of different calls (``fork_map(call, [f, g])``)."""
    return f()


def _read_all(fd: int) -> bytes:
    chunks = []
    while True:
        b = os.read(fd, 1 << 20)
        if not b:
            return b"".join(chunks)
        chunks.append(b)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def fork_map(fn: Callable, items: Sequence, workers: int = 2, fork: bool = True) -> list:
    """``[fn(x) for x in items]``, the items shared out as they come between this process and a forked child.

    ``fn``'s results must pickle (the child's come back through a pipe); its side effects on objects stay in the
    process that ran it, so ``fn`` must return all that is needed. An exception in ``fn`` is raised here; an item
    the child could not finish (it died) is done here. A fork costs ~20 ms (a 300 MB process): worth it for
    items of many small numpy calls (the GIL's); ``fork=False`` runs threads, as good for items that spend their
    time in large array operations (they release the GIL)."""
    items = list(items)
    n = len(items)
    if workers < 2 or n < 2:
        return [fn(x) for x in items]
    if not fork or not fork_allowed() or n > 16_000:  # (the work list must fit in a pipe: 64 KiB)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix=_POOL_PREFIX + "map") as pool:
            return list(pool.map(fn, items))
    return _forked(fn, items)


def _forked(fn: Callable, items: list) -> list:
    """:func:`fork_map`'s fork (BLAS threads are the caller's: :func:`o3dskin.correspondence.correspond` runs on
    one, so the two processes do not fight over the two cores)."""
    n = len(items)
    # the work list: a pipe of 2-byte item numbers; each process reads the next (a read of 2 bytes from a pipe is
    # atomic), so a slow item does not hold up the rest
    tok_r, tok_w = os.pipe()
    _write_all(tok_w, b"".join(i.to_bytes(2, "little") for i in range(n)))
    os.close(tok_w)

    def next_item():
        b = os.read(tok_r, 2)
        return int.from_bytes(b, "little") if len(b) == 2 else None

    def take_items():  # the child: take items until none is left, send back what it did
        done = []
        while (i := next_item()) is not None:
            ok, value = _outcome(fn, items[i])
            done.append((i, ok, value))
            if not ok:
                break
        return done

    pid, res_r = _fork(take_items)
    results: dict = {}
    reaped = False
    try:
        try:
            while (i := next_item()) is not None:
                results[i] = fn(items[i])
        finally:
            os.close(tok_r)
        data = _read_all(res_r)
        os.waitpid(pid, 0)
        reaped = True
        for i, ok, value in (pickle.loads(data) if data else []):
            if not ok:
                raise value
            results[i] = value
    finally:
        os.close(res_r)
        if not reaped:
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
    for i in range(n):  # what the child took and did not finish
        if i not in results:
            results[i] = fn(items[i])
    return [results[i] for i in range(n)]


def _fork(work: Callable) -> tuple:
    """A forked child that sends back ``work()`` pickled through a pipe and exits: (its pid, the pipe's read end)."""
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        global _IN_CHILD
        _IN_CHILD = True
        code = 0
        try:
            os.close(r)
            _write_all(w, pickle.dumps(work(), protocol=pickle.HIGHEST_PROTOCOL))
        except BaseException:  # noqa: BLE001 - the parent sees no data and does the work itself
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    return pid, r


def _outcome(fn: Callable, *args) -> tuple:
    """(True, ``fn(*args)``) or (False, the exception it raised, as it can travel)."""
    try:
        return True, fn(*args)
    except BaseException as e:  # noqa: BLE001 - re-raised in the parent
        return False, _portable(e)


def _portable(e: BaseException) -> BaseException:
    """``e`` if it survives pickling, else a RuntimeError carrying its traceback text."""
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        return RuntimeError("".join(traceback.format_exception(type(e), e, e.__traceback__)))


class Forked:
    """``fn()`` started in a forked process (:func:`fork_call`): :meth:`result` waits for it, :meth:`cancel`
    stops it (work that turned out not to be needed costs nothing more)."""

    def __init__(self, fn: Callable):
        self._fn, self._pid, self._fd, self._done = fn, None, None, False
        if fork_allowed():
            self._pid, self._fd = _fork(lambda: _outcome(fn))

    def result(self):
        """``fn()``'s value (computed here if no process could be forked, or the child died)."""
        if self._pid is None or self._done:  # (no child, or it was cancelled)
            return self._fn()
        try:
            data = _read_all(self._fd)
        finally:
            self._close()
        if not data:
            return self._fn()
        ok, value = pickle.loads(data)
        if not ok:
            raise value
        self._fn = lambda: value  # (asked again: the same value)
        return value

    def cancel(self) -> None:
        """Stop the child if it still runs (no-op without one)."""
        if self._pid is not None and not self._done:
            try:
                os.kill(self._pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self._close()

    def _close(self) -> None:
        if self._done:
            return
        self._done = True
        os.close(self._fd)
        try:
            os.waitpid(self._pid, 0)
        except ChildProcessError:
            pass

    def __del__(self):  # never leave a child behind
        try:
            self.cancel()
        except Exception:  # noqa: BLE001
            pass


def fork_call(fn: Callable) -> Forked:
    """Start ``fn()`` in a forked process (see :func:`fork_map` for when a fork is made) and return at once."""
    return Forked(fn)
