"""Work shared between this process and a forked one (o3dskin._parallel)."""
import os
import threading
import time

import numpy as np
import pytest

from o3dskin import _parallel
from o3dskin._parallel import fork_allowed, fork_map

needs_fork = pytest.mark.skipif(not fork_allowed(), reason="fork_map forks on Linux only")


def _square_with_pid(x):
    return x * x, os.getpid()


@needs_fork
def test_fork_map_shares_the_items_between_two_processes_and_keeps_their_order():
    items = list(range(40))
    out = fork_map(lambda x: (time.sleep(0.01), np.full(1000, x) ** 2, os.getpid(), _parallel._IN_CHILD)[1:], items)
    assert [int(a[0]) for a, _, _ in out] == [x * x for x in items]
    pids = {p for _, p, _ in out}
    assert os.getpid() in pids and len(pids) == 2  # both processes took some (items come as they are asked for)
    assert any(child for _, _, child in out) and not _parallel._IN_CHILD


@needs_fork
def test_closures_see_the_parents_state_and_side_effects_stay_in_the_child():
    big = np.arange(1_000_000.0)  # inherited, never pickled
    seen = []

    def fn(i):
        time.sleep(0.02)  # (slow enough for the child to take some)
        seen.append(i)
        return float(big[i * 1000])

    out = fork_map(fn, range(10))
    assert out == [float(i * 1000) for i in range(10)]
    assert 0 < len(seen) < 10  # the child's appends are its own


@needs_fork
def test_an_exception_in_either_process_is_raised_in_the_caller():
    def fn(x):
        if x == 3:
            raise ValueError(f"bad item {x}")
        return x

    for _ in range(3):  # item 3 may fall to either process
        with pytest.raises(ValueError, match="bad item 3"):
            fork_map(fn, range(8))

    def unpicklable(x):
        time.sleep(0.02)
        if _parallel._IN_CHILD:
            raise RuntimeError(lambda: x)  # a lambda cannot be pickled: it comes back as text
        return x

    with pytest.raises(RuntimeError, match="RuntimeError"):
        fork_map(unpicklable, range(8))


@needs_fork
def test_items_a_dead_child_took_are_done_by_the_caller():
    def fn(x):
        time.sleep(0.02)
        if _parallel._IN_CHILD:
            os._exit(3)  # the child dies on its first item
        return -x

    assert fork_map(fn, range(6)) == [-x for x in range(6)]


def test_threads_instead_when_a_fork_is_not_safe(monkeypatch):
    monkeypatch.setenv("O3DSKIN_FORK", "0")
    assert not fork_allowed()
    out = fork_map(_square_with_pid, range(5))
    assert [a for a, _ in out] == [0, 1, 4, 9, 16] and {p for _, p in out} == {os.getpid()}
    monkeypatch.delenv("O3DSKIN_FORK")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, name="user-thread")
    other.start()
    try:  # another thread of the user's (it may hold a lock a forked child would wait on forever)
        assert not fork_allowed()
        assert [a for a, _ in fork_map(_square_with_pid, range(5))] == [0, 1, 4, 9, 16]
    finally:
        stop.set()
        other.join()


@needs_fork
def test_no_fork_from_a_child_and_one_item_runs_here():
    out = fork_map(lambda x: (time.sleep(0.02), fork_allowed(), _parallel._IN_CHILD)[1:], range(6))
    assert all(allowed == (not child) for allowed, child in out) and any(child for _, child in out)
    assert fork_map(_square_with_pid, [7]) == [(49, os.getpid())]
    assert fork_map(_square_with_pid, []) == []


@needs_fork
def test_fork_call_runs_beside_and_can_be_stopped():
    from o3dskin._parallel import fork_call

    big = np.arange(10.0)
    job = fork_call(lambda: (os.getpid(), big.sum()))
    pid, total = job.result()
    assert pid != os.getpid() and total == 45.0
    assert job.result() == (pid, total)  # asked again: the child's value, not computed anew
    slow = fork_call(lambda: time.sleep(30) if _parallel._IN_CHILD else "here")
    t = time.perf_counter()
    slow.cancel()  # killed, not waited for
    assert time.perf_counter() - t < 5.0
    assert slow.result() == "here"  # asked for after all: computed in this process


def test_fork_call_without_a_fork_computes_on_result(monkeypatch):
    from o3dskin._parallel import fork_call

    monkeypatch.setenv("O3DSKIN_FORK", "0")
    calls = []
    job = fork_call(lambda: calls.append(1) or 7)
    assert calls == []  # nothing ran yet
    assert job.result() == 7 and calls == [1]
    job.cancel()


@needs_fork
def test_fork_call_raises_the_childs_exception():
    from o3dskin._parallel import fork_call

    def bad():
        raise KeyError("missing bone")

    with pytest.raises(KeyError, match="missing bone"):
        fork_call(bad).result()


@needs_fork
def test_fork_chain_shares_every_map_with_one_child():
    from o3dskin._parallel import fork_chain

    forks = []
    real_fork = os.fork

    def counted_fork():
        forks.append(1)
        return real_fork()

    between_pids = []

    def between(out):  # runs here, on the first map's values in order
        between_pids.append(os.getpid())
        return [("second", v) for v, _ in out]

    def first(x):
        time.sleep(0.01)
        return x * x, os.getpid()

    def second(item):
        time.sleep(0.01)
        return item[1] + 1, os.getpid(), _parallel._IN_CHILD

    def third_items(out2):  # (here too)
        between_pids.append(os.getpid())
        return [("third", v) for v, _, _ in out2]

    os.fork = counted_fork
    try:
        (_, out), (items2, out2), (items3, out3) = fork_chain(first, range(20), [(between, second),
                                                                               (third_items, second)])
    finally:
        os.fork = real_fork
    assert len(forks) == 1 and between_pids == [os.getpid()] * 2
    assert [v for v, _ in out] == [x * x for x in range(20)] and len({p for _, p in out}) == 2
    assert items2 == [("second", x * x) for x in range(20)]
    assert [v for v, _, _ in out2] == [x * x + 1 for x in range(20)]
    pids2 = {p for _, p, _ in out2}
    assert os.getpid() in pids2 and len(pids2) == 2 and any(c for _, _, c in out2)  # (both took some)
    assert items3 == [("third", x * x + 1) for x in range(20)]
    assert [v for v, _, _ in out3] == [x * x + 2 for x in range(20)]
    assert len({p for _, p, _ in out3}) == 2


@needs_fork
def test_fork_chain_raises_either_maps_exception_and_survives_a_dead_child():
    from o3dskin._parallel import fork_chain

    def bad_first(x):
        time.sleep(0.01)
        if x == 5:
            raise ValueError("first map, item 5")
        return x

    for _ in range(2):  # item 5 may fall to either process
        with pytest.raises(ValueError, match="first map, item 5"):
            fork_chain(bad_first, range(10), [(list, lambda y: y)])

    def bad_second(y):
        time.sleep(0.01)
        if y == 7:
            raise KeyError("second map, item 7")
        return y

    for _ in range(2):
        with pytest.raises(KeyError, match="second map, item 7"):
            fork_chain(lambda x: (time.sleep(0.01), x)[1], range(10), [(list, bad_second)])

    def dies_in_second(y):
        time.sleep(0.01)
        if _parallel._IN_CHILD:
            os._exit(3)
        return -y

    (_, out), (items2, out2), (items3, out3) = fork_chain(lambda x: (time.sleep(0.01), x)[1], range(8),
                                                         [(list, dies_in_second), (list, lambda y: y + 1)])
    assert out == items2 == list(range(8)) and out2 == items3 == [-y for y in range(8)]
    assert out3 == [1 - y for y in range(8)]


@needs_fork
def test_fork_map_ahead_runs_beside_and_the_caller_joins_in():
    from o3dskin._parallel import fork_map_ahead

    def fn(x):
        time.sleep(0.2)
        return x + 1, os.getpid()

    job = fork_map_ahead(fn, range(6))
    time.sleep(0.1)  # (the child has started its first item)
    out = job.result()
    assert [v for v, _ in out] == [1, 2, 3, 4, 5, 6]
    pids = [p for _, p in out]
    assert pids[0] != os.getpid() and os.getpid() in pids  # the child's first, this process took some
    assert job.result() is out
    slow = fork_map_ahead(lambda x: time.sleep(30) if _parallel._IN_CHILD else x, [1, 2])
    t = time.perf_counter()
    slow.cancel()  # killed, not waited for
    assert time.perf_counter() - t < 5.0
    assert slow.result() == [1, 2]  # asked for after all: computed here


def test_fork_chain_and_ahead_without_a_fork(monkeypatch):
    from o3dskin._parallel import fork_chain, fork_map_ahead

    monkeypatch.setenv("O3DSKIN_FORK", "0")
    (_, out), (items2, out2) = fork_chain(lambda x: x * 2, range(5), [(lambda o: o[::-1], lambda y: (y, os.getpid()))])
    assert out == [0, 2, 4, 6, 8] and items2 == [8, 6, 4, 2, 0] and [y for y, _ in out2] == items2
    calls = []
    job = fork_map_ahead(lambda x: calls.append(x) or x, [3, 4])
    assert calls == []  # nothing ran yet
    assert job.result() == [3, 4] and calls == [3, 4]
