"""Two-stage streaming: the backend of frame n+1 runs in a worker thread while the caller's thread
post-processes frame n.

Both backends release the GIL while they compute (onnxruntime's ``run``, VART's
``execute_async``), so a second thread is enough to overlap them with the numpy/OpenCV
post-processing; throughput then approaches 1 / max(t_backend, t_post) instead of
1 / (t_backend + t_post). The worker's own Python work (``prepare``: reading and preprocessing the
next frame) is done before it hands the current result over: handed over first, the caller's
post-processing and the worker's preprocessing would compete for the GIL (OpenCV drops it inside a
call, the caller takes it, and the worker waits out the caller's whole post-processing), which
adds the post-processing back onto the worker's period. Done first, the post-processing runs while
the worker is inside the backend, which holds no GIL. The hand-over queue is bounded (the worker is never more than
``queue_size`` + 1 frames ahead, so memory stays flat), results come in input order, and any
exit — exhausted input, an error in either stage, the caller breaking out of the loop or
KeyboardInterrupt — stops the worker and joins it before control returns to the caller; an error
raised in the worker is re-raised in the caller's thread.
"""

import queue
import threading
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Optional, TypeVar

from ..core.errors import ConfigError

DEFAULT_QUEUE_SIZE = 2
_POLL_S = 0.05  # how often a worker blocked on a full queue checks for a stop request

Item = TypeVar("Item")
Prepared = TypeVar("Prepared")
Staged = TypeVar("Staged")
Result = TypeVar("Result")


@dataclass
class _Failure:
    """An exception raised in the worker, carried to the caller's thread."""

    error: BaseException


_DONE = object()


def pipelined(
    items: Iterable[Item],
    produce: Callable[[Prepared], Staged],
    consume: Callable[[Staged], Result],
    queue_size: int = DEFAULT_QUEUE_SIZE,
    name: str = "superpoint-stream",
    prepare: Optional[Callable[[Item], Prepared]] = None,
) -> Iterator[Result]:
    """``consume(produce(prepare(item)))`` for every item, in order; ``prepare`` (default: none),
    ``produce`` and the iteration of ``items`` run in a worker thread, ``consume`` in the caller's.

    The worker prepares item n+1 before it hands over ``produce``'s result for item n (an error
    there still hands over item n first). It starts on the first ``next()`` and is joined
    whenever the generator ends or is closed; it finishes the call it is in before it stops.
    """
    if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
        raise ConfigError(f"queue_size must be an integer >= 1, got {queue_size!r}")
    return _stream(items, produce, consume, queue_size, name, prepare or _unchanged)


def _unchanged(item):
    return item


def _stream(items, produce, consume, queue_size: int, name: str, prepare):
    staged: "queue.Queue" = queue.Queue(maxsize=queue_size)
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                staged.put(entry, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def upcoming(source):
        for item in source:
            return prepare(item)
        return _DONE

    def work() -> None:
        result = _DONE  # a produced result not yet handed over
        try:
            source = iter(items)
            ahead = upcoming(source)
            while ahead is not _DONE and not stop.is_set():
                result = produce(ahead)
                ahead = upcoming(source)
                if not put(result):
                    return
                result = _DONE
        except BaseException as exc:  # everything, KeyboardInterrupt included, goes to the caller
            if result is _DONE or put(result):
                put(_Failure(exc))
            return
        put(_DONE)

    worker = threading.Thread(target=work, name=name, daemon=True)
    worker.start()
    try:
        while True:
            entry = staged.get()
            if entry is _DONE:
                return
            if isinstance(entry, _Failure):
                raise entry.error
            yield consume(entry)
    finally:
        stop.set()
        worker.join()
