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
_MAX_ITEMS = 16_000  # items a forked map shares out: their 2-byte numbers must fit in a pipe (64 KiB)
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
    if not fork or not fork_allowed() or n > _MAX_ITEMS:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix=_POOL_PREFIX + "map") as pool:
            return list(pool.map(fn, items))
    return _forked(fn, items)


def _forked(fn: Callable, items: list) -> list:
    """:func:`fork_map`'s fork (BLAS threads are the caller's: :func:`o3dskin.correspondence.correspond` runs on
    one, so the two processes do not fight over the two cores)."""
    return _Shared(fn, items).results()


class _Shared:
    """Items of ``fn`` shared out as they come between a forked child, started at once, and this process from
    :meth:`results` on: a pipe of 2-byte item numbers, each process reads the next (a read of 2 bytes from a pipe
    is atomic), so a slow item does not hold up the rest."""

    def __init__(self, fn: Callable, items: list):
        self._fn, self._items = fn, items
        self._tok = _token_pipe(len(items))
        self._pid, self._up = _fork(lambda up: _send(up, _take_all(fn, items, self._tok)))
        self._open = True

    def results(self) -> list:
        """Every item's ``fn`` value, in order: the items no process has taken yet are done here, then the
        child's are collected (an item it could not finish is done here; its exception is raised here)."""
        reaped = False
        try:
            out = _share_here(self._fn, self._items, self._tok, self._up)
            os.waitpid(self._pid, 0)
            reaped = True
            return out
        finally:
            self._close(reaped)

    def cancel(self) -> None:
        """Stop the child and close the pipes (the items are not needed)."""
        self._close(False)

    def _close(self, reaped: bool) -> None:
        if self._open:
            self._open = False
            os.close(self._tok)
            os.close(self._up)
            if not reaped:
                _kill(self._pid)


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


def _fork(work: Callable, close: Sequence = ()) -> tuple:
    """A forked child that runs ``work(up)`` — it sends its results with :func:`_send` on the pipe ``up`` — and
    exits; ``close``: the parent's pipe ends the child must not hold. Returns (its pid, the pipe's read end)."""
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        global _IN_CHILD
        _IN_CHILD = True
        code = 0
        try:
            for fd in (r, *close):
                os.close(fd)
            work(w)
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
            self._pid, self._fd = _fork(lambda up: _send(up, _outcome(fn)))

    def result(self):
        """``fn()``'s value (computed here if no process could be forked, or the child died)."""
        if self._pid is None or self._done:  # (no child, or it was cancelled)
            return self._fn()
        try:
            got = _receive(self._fd)
        finally:
            self._close()
        if got is None:
            return self._fn()
        ok, value = got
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


def _send(fd: int, value) -> None:
    data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    _write_all(fd, len(data).to_bytes(8, "little") + data)


def _receive(fd: int):
    """The next :func:`_send` message of pipe ``fd``; None if its writer closed it first (it died)."""
    def exactly(n: int):
        chunks, got = [], 0
        while got < n:
            b = os.read(fd, min(n - got, 1 << 20))
            if not b:
                return None
            chunks.append(b)
            got += len(b)
        return b"".join(chunks)

    head = exactly(8)
    data = None if head is None else exactly(int.from_bytes(head, "little"))
    return None if data is None else pickle.loads(data)


def _token_bytes(n: int) -> bytes:
    return b"".join(i.to_bytes(2, "little") for i in range(n))


def _token_pipe(n: int) -> int:
    """The read end of a pipe holding the item numbers 0..n-1 (its write end closed: read to the end, it is
    empty)."""
    r, w = os.pipe()
    _write_all(w, _token_bytes(n))
    os.close(w)
    return r


def _take(tok: int):
    """The next item number of token pipe ``tok``, None when none is left."""
    b = os.read(tok, 2)
    return int.from_bytes(b, "little") if len(b) == 2 else None


def _take_all(fn: Callable, items: list, tok: int) -> list:
    """The child's share of a map: (item, ok, value) of each item it took, up to the first that failed."""
    done = []
    while (i := _take(tok)) is not None:
        ok, value = _outcome(fn, items[i])
        done.append((i, ok, value))
        if not ok:
            break
    return done


def _share_here(fn: Callable, items: list, tok: int, up: int) -> list:
    """This process's share of a map (the items left in ``tok``), then the child's (its message on ``up``)
    merged in; what the child took and did not finish is done here, its exception raised here."""
    results: dict = {}
    while (i := _take(tok)) is not None:
        results[i] = fn(items[i])
    for i, ok, value in _receive(up) or []:
        if not ok:
            raise value
        results[i] = value
    for i in range(len(items)):
        if i not in results:
            results[i] = fn(items[i])
    return [results[i] for i in range(len(items))]


def fork_chain(fn: Callable, items: Sequence, then: Sequence = (), workers: int = 2) -> list:
    """``out = [fn(x) for x in items]``, then for each ``(between, fn_k)`` of ``then`` in turn: ``items_k =
    list(between(the previous map's values))`` (here) and ``[fn_k(y) for y in items_k]``. Every map is shared
    out as :func:`fork_map` shares its items, with one forked child for them all (a fork of a large process costs
    ~10 ms, and after it each process's first write to every page they share several times that). The later
    maps' items must pickle: the child gets them through a pipe. Returns [(items, out), (items_2, out_2), ...]."""
    items = list(items)
    if workers < 2 or len(items) < 2 or not fork_allowed() or len(items) > _MAX_ITEMS:
        done = [(items, fork_map(fn, items, workers))]
        for between, fn_k in then:
            items_k = list(between(done[-1][1]))
            done.append((items_k, fork_map(fn_k, items_k, workers)))
        return done
    fns = [fn] + [f for _, f in then]
    tok_r, tok_w = zip(*(os.pipe() for _ in fns))  # each map's item numbers (the later ones' once known)
    tok_w = list(tok_w)
    down_r, down_w = os.pipe()  # the later maps' items, to the child

    def child(up):
        shared = items
        for k, f in enumerate(fns):
            done = _take_all(f, shared, tok_r[k])
            _send(up, done)
            if k + 1 == len(fns) or not all(ok for _, ok, _ in done):
                return
            shared = _receive(down_r)
            if shared is None:
                return

    def numbers(k: int, n: int) -> None:  # the map's item numbers, all at once (then the pipe reads empty)
        _write_all(tok_w[k], _token_bytes(n))
        os.close(tok_w[k])
        tok_w[k] = None

    numbers(0, len(items))
    pid, up_r = _fork(child, close=(down_w, *tok_w[1:]))
    os.close(down_r)
    reaped = False
    try:
        done = [(items, _share_here(fn, items, tok_r[0], up_r))]
        for k, (between, fn_k) in enumerate(then, 1):
            items_k = list(between(done[-1][1]))
            shared = items_k if len(items_k) <= _MAX_ITEMS else []
            try:
                _send(down_w, shared)
            except BrokenPipeError:  # (the child is gone: this map's items all done here)
                pass
            numbers(k, len(shared))
            out_k = _share_here(fn_k, shared, tok_r[k], up_r)
            done.append((items_k, out_k if shared is items_k else fork_map(fn_k, items_k, workers)))
        os.waitpid(pid, 0)
        reaped = True
        return done
    finally:
        for fd in (*tok_r, *(w for w in tok_w if w is not None), down_w, up_r):
            os.close(fd)
        if not reaped:
            _kill(pid)


class ForkedMap:
    """``[fn(x) for x in items]`` started in a forked process (:func:`fork_map_ahead`): :meth:`result` does the
    items the child has not started yet in this process, and waits for the rest; :meth:`cancel` stops the
    child."""

    def __init__(self, fn: Callable, items: Sequence):
        self._fn, self._items = fn, list(items)
        self._shared = _Shared(fn, self._items) if len(self._items) and fork_allowed() else None
        self._value = None

    def result(self) -> list:
        """The items' values, in order (all computed here if no process could be forked)."""
        if self._value is None:
            if self._shared is None:
                self._value = [self._fn(x) for x in self._items]
            else:
                shared, self._shared = self._shared, None
                self._value = shared.results()
        return self._value

    def cancel(self) -> None:
        """Stop the child if it still runs (no-op without one)."""
        if self._shared is not None:
            self._shared.cancel()
            self._shared = None  # (asked for after all: computed here)

    def __del__(self):  # never leave a child behind
        try:
            self.cancel()
        except Exception:  # noqa: BLE001
            pass


def fork_map_ahead(fn: Callable, items: Sequence) -> ForkedMap:
    """Start ``[fn(x) for x in items]`` in a forked process and return at once (see :func:`fork_map` for when a
    fork is made); the caller joins in on :meth:`ForkedMap.result`."""
    return ForkedMap(fn, items)
