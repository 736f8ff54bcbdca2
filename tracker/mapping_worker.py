"""Where the map maker runs: in a worker process, beside the tracking loop (PTAM's parallel mapping), or in-process and
synchronously (the deterministic mode: the same messages in the same order, for tests and reproducible benchmarks).

Both transports have the same four calls: ``submit(message)`` (never blocks), ``poll()`` (the updates that have
arrived, never blocks), ``finish()`` (every remaining update, the final one last; waits for the worker) and
``close()``. A worker that raises or dies becomes a FAILED update (``tracker.messages.failure_update``) with the
reason, never a hang: the tracking loop goes on without it.

Why a process and not a thread: GTSAM's Python bindings hold the GIL during ``ISAM2.update`` and LM optimisation,
so a mapping thread would stall tracking. Keyframes that queue up while the worker is busy are taken in one batch
(one optimisation for all of them). The worker is a fresh interpreter (no fork of a process that has OpenCV / TBB
threads).
"""

from __future__ import annotations

import enum
import gc
import logging
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from dataclasses import dataclass, field

from slamscale.camera import PinholeCamera
from tracker.local_mapping import BackendKind, DffContext, LocalMapping, LocalMappingConfig
from tracker.messages import KeyframeMessage, MapperStatus, MapUpdate, failure_update

logger = logging.getLogger(__name__)

_FINISH = "finish"
_DONE = "done"
_READY = "ready"


class MappingMode(enum.Enum):
    PARALLEL = "parallel"  # a worker process: tracking never waits for the optimisation
    DETERMINISTIC = "deterministic"  # in-process, each keyframe mapped before tracking goes on (reproducible)


@dataclass(frozen=True)
class MappingSpec:
    """Everything the worker needs to build its LocalMapping (picklable)."""

    camera: PinholeCamera
    config: LocalMappingConfig = field(default_factory=LocalMappingConfig)
    dff: DffContext | None = None

    def build(self) -> LocalMapping:
        return LocalMapping(self.camera, self.config, self.dff)

    @property
    def optimises(self) -> bool:
        """Whether the map is optimised (a GTSAM back end), not only triangulated."""
        return self.config.backend is not BackendKind.NONE

    @property
    def refinds(self) -> bool:
        """Whether the mapper re-finds its points in its kept keyframes (``tracker.refind``): the tracker then sends
        each keyframe's image with it."""
        return self.optimises and self.config.refind.enabled


def _short(exc: BaseException) -> str:
    first = (str(exc).strip().splitlines() or [""])[0]
    return f"{type(exc).__name__}: {first}"


class SynchronousMapping:
    """The deterministic transport: ``submit`` maps the keyframe at once."""

    def __init__(self, spec: MappingSpec) -> None:
        self.optimises, self.refinds = spec.optimises, spec.refinds
        self._core = spec.build()
        self._updates: list[MapUpdate] = []
        self._failed = False

    @property
    def core(self) -> LocalMapping:
        """The map maker itself (in this process)."""
        return self._core

    def submit(self, message: KeyframeMessage) -> None:
        if self._failed:
            return
        try:
            self._updates.extend(self._core.process([message]))
        except Exception as exc:  # noqa: BLE001  the mapper's failure is a status, the run goes on
            logger.error("mapping failed at keyframe %d: %s", self._core.current_keyframe, _short(exc))
            logger.debug("%s", traceback.format_exc())
            self._fail(f"mapping failed at keyframe {self._core.current_keyframe}: {_short(exc)}")

    def _fail(self, reason: str) -> None:
        self._failed = True
        self._updates.append(failure_update(self._core.version + 1, self._core.generation, reason))

    def wait(self, timeout_s: float) -> list[MapUpdate]:
        """Nothing is ever in flight: the same as ``poll``."""
        return self.poll()

    def poll(self) -> list[MapUpdate]:
        out, self._updates = self._updates, []
        return out

    def finish(self) -> list[MapUpdate]:
        if not self._failed:
            try:
                self._updates.append(self._core.finish())
            except Exception as exc:  # noqa: BLE001
                self._fail(f"the final mapping step failed: {_short(exc)}")
        return self.poll()

    def close(self) -> None:
        pass


def _worker_main(conn) -> None:
    """The worker process: the spec, then batches of queued keyframes in, updates out, until FINISH."""
    spec: MappingSpec = conn.recv()
    core = spec.build()
    conn.send(_READY)
    try:
        while True:
            batch = [conn.recv()]
            while batch[-1] != _FINISH and conn.poll():
                batch.append(conn.recv())
            finishing = batch[-1] == _FINISH
            messages = [m for m in batch if m != _FINISH]
            if messages:
                for update in core.process(messages, keyframe_waiting=conn.poll):
                    conn.send(update)
                # what survived the batch is the map: out of the collector's full passes, which otherwise scan it
                # all (up to 105 ms at a time on the 300 s session's mapper) while the tracker waits for points
                gc.freeze()
            if finishing:
                conn.send(core.finish())
                break
    except (EOFError, BrokenPipeError):  # the tracking side is gone: nothing to report to
        return
    except Exception as exc:  # noqa: BLE001  reported to the tracking loop as a FAILED update
        conn.send(failure_update(core.version + 1, core.generation,
                                 f"mapping failed at keyframe {core.current_keyframe}: {_short(exc)}"))
        conn.send(traceback.format_exc())
    conn.send(_DONE)


class ProcessMapping:
    """The parallel transport: the map maker in a worker process (``python -m tracker.mapping_worker``) on a
    socket pair. Started as a fresh interpreter, not with multiprocessing's spawn, so that a host script without an
    ``if __name__ == "__main__"`` guard is not re-run in the worker. ``submit`` hands the message to a sender
    thread, so it never blocks even while the worker is busy inside GTSAM."""

    def __init__(self, spec: MappingSpec, start_timeout_s: float = 120.0, finish_timeout_s: float = 3600.0) -> None:
        self.optimises, self.refinds = spec.optimises, spec.refinds
        parent, child = socket.socketpair()
        self._process = subprocess.Popen([sys.executable, "-m", "tracker.mapping_worker", str(child.fileno())],
                                         pass_fds=[child.fileno()], stdin=subprocess.DEVNULL)
        child.close()
        self._conn = Connection(parent.detach())
        self._outgoing: queue.SimpleQueue = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_loop, name="slamscale-mapping-sender", daemon=True)
        self._sender.start()
        self._outgoing.put(spec)
        self._done = False
        self._failed = False
        self._early: list = []
        self._last_version = 0
        self._generation = 0
        self._finish_timeout_s = float(finish_timeout_s)
        self._wait_ready(start_timeout_s)

    def _wait_ready(self, timeout_s: float) -> None:
        """Wait until the worker has imported GTSAM and built its mapper, so that the first keyframes are mapped at
        once; a worker that dies or does not start in time becomes the FAILED update of the first poll."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._process.poll() is None:
            try:
                if self._conn.poll(0.1):
                    item = self._conn.recv()
                    if item != _READY:
                        self._early.append(item)
                    return
            except (EOFError, OSError):
                break
        code = self._process.poll()
        why = f"exit code {code}" if code is not None else f"not ready after {timeout_s:g} s"
        self._early.append(failure_update(1, 0, f"the mapping worker did not start ({why})"))
        self._early.append(_DONE)
        self._failed = True

    def _send_loop(self) -> None:
        while True:
            item = self._outgoing.get()
            if item is None:
                return
            try:
                self._conn.send(item)
            except OSError:  # the worker died: _receive reports it
                return

    def submit(self, message: KeyframeMessage) -> None:
        if self._failed or self._done:
            return
        self._generation = message.generation
        self._outgoing.put(message)

    def _died(self) -> list[MapUpdate]:
        self._done = True
        if self._failed:
            return []
        self._failed = True
        try:
            code = self._process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:  # its socket closed but it lives on: stop it
            self._process.kill()
            code = self._process.wait()
        how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
        return [failure_update(self._last_version + 1, self._generation, f"the mapping worker died ({how})")]

    def _receive(self, timeout_s: float) -> list[MapUpdate]:
        out: list[MapUpdate] = []
        while not self._done:
            try:
                if self._early:
                    item = self._early.pop(0)
                elif not self._conn.poll(timeout_s):
                    if self._process.poll() is not None:
                        out.extend(self._died())
                    break
                else:
                    item = self._conn.recv()
            except (EOFError, OSError):
                out.extend(self._died())
                break
            if item == _DONE:
                self._done = True
                break
            if isinstance(item, str):
                logger.debug("mapping worker traceback:\n%s", item)
                continue
            if item.status is not MapperStatus.OK:
                self._failed = True
                logger.error("%s", item.reason)
            self._last_version = item.version
            out.append(item)
        return out

    def poll(self) -> list[MapUpdate]:
        return self._receive(0.0)

    def wait(self, timeout_s: float) -> list[MapUpdate]:
        """The updates that arrive within ``timeout_s`` (and any that follow them closely)."""
        return self._receive(timeout_s)

    def finish(self) -> list[MapUpdate]:
        """Every remaining update; waits while the worker is alive and working (its process is checked every half
        second), at most ``finish_timeout_s`` (then the worker is stopped and the mapping reported FAILED)."""
        if not self._done and not self._failed:
            self._outgoing.put(_FINISH)
        out: list[MapUpdate] = []
        deadline = time.monotonic() + self._finish_timeout_s
        while not self._done:
            if time.monotonic() > deadline:
                self.close()
                self._done = True
                if not self._failed:
                    self._failed = True
                    out.append(failure_update(self._last_version + 1, self._generation,
                                              f"the mapping worker did not finish within {self._finish_timeout_s:g} s"))
                break
            out.extend(self._receive(0.5))
        return out

    def close(self) -> None:
        self._outgoing.put(None)
        if self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        self._conn.close()


def open_mapping(mode: MappingMode, spec: MappingSpec):
    """The transport for ``mode``."""
    return ProcessMapping(spec) if mode is MappingMode.PARALLEL else SynchronousMapping(spec)


if __name__ == "__main__":  # the worker process (ProcessMapping starts it)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s (mapping worker): %(message)s")
    import cv2

    cv2.setNumThreads(1)  # one core for the worker; the tracking loop has the other
    _worker_main(Connection(int(sys.argv[1])))
