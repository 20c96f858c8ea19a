"""Two-stage streaming: the backend of frame n+1 runs in a worker thread while the caller's thread
post-processes frame n.

Both backends release the GIL while they compute (onnxruntime's ``run``, VART's
``execute_async``), so a second thread is enough to overlap them with the numpy/OpenCV
post-processing; throughput then approaches 1 / max(t_backend, t_post) instead of
1 / (t_backend + t_post). The hand-over queue is bounded (the worker is never more than
``queue_size`` + 1 frames ahead, so memory stays flat), results come in input order, and any
exit — exhausted input, an error in either stage, the caller breaking out of the loop or
KeyboardInterrupt — stops the worker and joins it before control returns to the caller; an error
raised in the worker is re-raised in the caller's thread.
"""
import queue
import threading
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, TypeVar

from .errors import ConfigError

DEFAULT_QUEUE_SIZE = 2
_POLL_S = 0.05  # how often a worker blocked on a full queue checks for a stop request

Item = TypeVar("Item")
Staged = TypeVar("Staged")
Result = TypeVar("Result")


@dataclass
class _Failure:
    """An exception raised in the worker, carried to the caller's thread."""

    error: BaseException


_DONE = object()


def pipelined(items: Iterable[Item], produce: Callable[[Item], Staged], consume: Callable[[Staged], Result],
              queue_size: int = DEFAULT_QUEUE_SIZE, name: str = "superpoint-stream") -> Iterator[Result]:
    """``consume(produce(item))`` for every item, in order; ``produce`` (and the iteration of
    ``items``) runs in a worker thread, ``consume`` in the caller's thread.

    The worker starts on the first ``next()`` and is joined whenever the generator ends or is
    closed; it finishes the ``produce`` call it is in before it stops.
    """
    if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
        raise ConfigError(f"queue_size must be an integer >= 1, got {queue_size!r}")
    return _stream(items, produce, consume, queue_size, name)


def _stream(items, produce, consume, queue_size: int, name: str):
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

    def work() -> None:
        try:
            for item in items:
                if stop.is_set() or not put(produce(item)):
                    return
        except BaseException as exc:  # everything, KeyboardInterrupt included, goes to the caller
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
