"""One engine for fanning independent items (rollout episodes, dataset episodes, bench scenes) out
over Ray, or running them in this process: :func:`ordered_map`.

It sits on the ground floor beside :mod:`kdil_studio.io` so that every floor that maps over
items (matching's :class:`~kdil_studio.matching.dataset.DatasetMatcher`, the simulator's
rollouts, the benchmarks) calls the same engine; it imports no other floor, and Ray (the
``[ray]`` extra) only when a :class:`RaySpec` is given.

With Ray, each item is one task; the results come back in the items' order, each as soon as
it and all before it are done, so the caller's progress bar and its writes advance in order.
Tasks only compute: the caller (the driver) writes every output, atomically, as today, so a
killed worker never leaves a half-written file. A task whose worker dies (killed, out of
memory, its node lost) is retried by Ray (``max_retries``); the retry is reported through
``on_retry``. An error the task raises itself (a :class:`~kdil_studio.errors.KdilError`, a
bug) is not retried: it is deterministic, and it is raised in the driver as it would be serially.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from kdil_studio.errors import KdilError, first_line

T = TypeVar("T")
R = TypeVar("R")


class FanOutError(KdilError):
    """Ray could not be reached, or a task's worker kept dying after its retries."""


@dataclass(frozen=True)
class RaySpec:
    """Where to run the tasks of :func:`ordered_map`.

    ``address`` None starts (or reuses) a local Ray instance on this machine's CPUs
    (``ray.init()``); ``"auto"`` or ``"HOST:6379"`` joins a running cluster (``ray start
    --head`` on the head node; see docs/scale.md).
    """

    address: str | None = None
    max_retries: int = 3
    """Retries of a task whose worker died (Ray's ``max_retries``); 0 fails at the first death."""
    num_cpus: float = 1.0
    """CPUs each task reserves (Ray's ``num_cpus``): how many run at once on a node."""


@dataclass(frozen=True)
class Retry:
    """A task that needed more than one attempt (its earlier workers died)."""

    index: int
    """The item's position in ``items``."""
    attempts: int
    """Attempts it took, >= 2 (the last one succeeded)."""


def ray_spec(use_ray: bool, address: str | None) -> RaySpec | None:
    """The spec of the CLI's ``--ray`` / ``--ray-address ADDRESS`` (an address implies Ray), or None (serial)."""
    return RaySpec(address=address) if use_ray or address else None


def ordered_map(fn: Callable[[T], R], items: Sequence[T], ray: RaySpec | None = None,
                progress: Callable[[int, int], None] | None = None,
                on_retry: Callable[[Retry], None] | None = None) -> Iterator[R]:
    """``fn(item)`` of every item, yielded in order.

    Args:
        fn: a picklable callable (a module-level function, or a frozen dataclass with
            ``__call__``) when ``ray`` is given: it is shipped to the workers once.
        items: the work, one task per item (each picklable with Ray).
        ray: run on Ray (module docstring); None runs in this process, one item after another
            (so does an empty ``items``: Ray is not started for nothing).
        progress: ``progress(done, total)`` after each yielded result (and ``(0, total)`` first).
        on_retry: called, in order, for each item whose worker died before it succeeded.

    Raises:
        FanOutError: Ray is not installed or not reachable, or an item's worker died more
            than ``ray.max_retries`` times.
        Whatever ``fn`` raises (a KdilError as itself); the items not yet begun are not run.
    """
    total = len(items)
    if progress is not None:
        progress(0, total)
    if ray is None or not items:
        for n, item in enumerate(items):
            yield fn(item)
            if progress is not None:
                progress(n + 1, total)
        return
    yield from _ray_map(fn, items, ray, progress, on_retry)


def connect(spec: RaySpec) -> Any:
    """The ``ray`` module, initialised for ``spec`` (an already initialised Ray is reused as it is)."""
    try:
        import ray
    except ImportError:
        raise FanOutError("--ray needs Ray: pip install 'kdil-studio[ray]' (or pip install ray)") from None
    if not ray.is_initialized():
        _check_reachable(spec.address)
        try:
            ray.init(address=spec.address, log_to_driver=False, include_dashboard=False,
                     configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = spec.address or "a local instance"
            raise FanOutError(f"cannot start or join Ray at {where}: {first_line(exc)}") from None
    return ray


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` nobody listens on at once (Ray itself keeps retrying for minutes)."""
    import socket

    if address is None or address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise FanOutError(f"--ray-address must be auto or HOST:PORT (the head's GCS port, 6379 by default), got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise FanOutError(f"cannot reach Ray at {address}: {exc.strerror or exc}; start the head with "
                          "`ray start --head` (docs/scale.md)") from None


def cluster_cpus(spec: RaySpec) -> float:
    """The CPUs of the Ray cluster ``spec`` names (joined or started as :func:`connect` does)."""
    return float(connect(spec).cluster_resources().get("CPU", 0.0))


def _ray_map(fn: Callable[[T], R], items: Sequence[T], spec: RaySpec,
             progress: Callable[[int, int], None] | None, on_retry: Callable[[Retry], None] | None) -> Iterator[R]:
    ray = connect(spec)
    ledger = ray.remote(num_cpus=0)(_Ledger).remote()
    task = ray.remote(_attempt).options(max_retries=spec.max_retries, retry_exceptions=False,
                                        num_cpus=spec.num_cpus)
    fn_ref = ray.put(fn)
    refs = [task.remote(fn_ref, item, n, ledger) for n, item in enumerate(items)]
    try:
        for n, ref in enumerate(refs):
            try:
                attempts, result = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause
                raise (cause if isinstance(cause, BaseException) else FanOutError(first_line(exc))) from None
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                    ray.exceptions.ObjectLostError) as exc:
                raise FanOutError(f"item {n}: its worker died, {spec.max_retries + 1} attempt(s) spent "
                                  f"({type(exc).__name__}); see the Ray logs under /tmp/ray") from None
            refs[n] = None  # the driver holds no finished result longer than needed
            if attempts > 1 and on_retry is not None:
                on_retry(Retry(n, attempts))
            yield result
            if progress is not None:
                progress(n + 1, len(items))
    finally:
        # The items not yet done stop here: a task that has not begun sees the ledger stopped and
        # skips its item; one that is running finishes it and its result is dropped. No
        # ray.cancel: it races a task's completion and aborts the driver (Ray 2.61, "Tried to
        # complete task that was not pending", ray-project/ray#54846). The ledger goes with the
        # last task holding it.
        ledger.stop.remote()


def _attempt(fn: Callable[[T], R], item: T, index: int, ledger: Any) -> tuple[int, R | None]:
    """One Ray task: (this attempt's number, ``fn(item)``), or (0, None) without calling ``fn``
    once the map has stopped; the ledger counts attempts per item."""
    import ray

    attempts = ray.get(ledger.begin.remote(index))
    return (attempts, fn(item)) if attempts else (0, None)


class _Ledger:
    """A Ray actor counting the attempts of each item (a retried task keeps no state of its own),
    and the map's stop: once stopped, :meth:`begin` answers 0."""

    def __init__(self) -> None:
        self.attempts: dict[int, int] = {}
        self.stopped = False

    def begin(self, index: int) -> int:
        """This attempt's number (1 for the first) of item ``index``, or 0 once stopped."""
        if self.stopped:
            return 0
        self.attempts[index] = self.attempts.get(index, 0) + 1
        return self.attempts[index]

    def stop(self) -> None:
        """No item begins after this."""
        self.stopped = True
