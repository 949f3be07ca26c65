"""A file-only Rerun recording written by a helper process while the loop runs.

``mms-twin run`` writes ``recording.rrd`` through :class:`~mms_twin.io.rerun_sink.RerunSink`.
Made in the run's own process, the sink costs the run rerun's import (~0.4 s) and, for the
default 10 s run, ~60 ms of sending and encoding after the loop, on the loop's core
(docs/plant.md, "The closed loop against bare physics"). :class:`RecorderProcess` runs the same
sink in a child interpreter, started before the run builds anything: the child imports rerun
on the other core while the run starts up, gets each block of trace rows as the loop produces
it, and encodes it while the loop goes on. The run waits only for the last block and the file's
close.

The contract is the sink's: :meth:`RecorderProcess.send_chunk`, ``set_properties``, ``close``
and ``abort`` do what :class:`~mms_twin.io.rerun_sink.RerunSink`'s do, to a file the child
writes as ``.<name>.partial`` and moves into place at ``close``. A failure in the child (a Rerun
error, a full disk, the child killed) is raised in the run by the next call, as the sink would
raise it, so the run's guard reports it and goes on without a recording.

Protocol: frames of an 8-byte little-endian length and a pickle, the run to the child on its
stdin (``open``, ``chunk``, ``properties``, ``close``, ``abort``), the child's replies on its
stdout (``error``, ``closed``). The child is in a session of its own, so a Ctrl-C at the
terminal reaches only the run, which decides what becomes of the recording; when the run goes
away (its end of the pipe closes), the child drops the partial file and exits.
"""

from __future__ import annotations

import os
import pickle
import queue
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

__all__ = ["CLOSE_TIMEOUT", "RecorderProcess"]

CLOSE_TIMEOUT = 120.0
"""s, how long :meth:`RecorderProcess.close` waits for the child to finish the file."""

_HEADER = struct.Struct("<Q")


def _write_frame(stream: IO[bytes], message: Any) -> None:
    payload = pickle.dumps(message, protocol=5)
    stream.write(_HEADER.pack(len(payload)))
    stream.write(payload)
    stream.flush()


def _read_frame(stream: IO[bytes]) -> bytes | None:
    """One frame's payload, or None at the end of the stream."""
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack(header)
    payload = stream.read(size)
    return payload if len(payload) == size else None


def _pump(stream: IO[bytes], into: queue.Queue) -> None:
    """Move frames from ``stream`` into ``into`` until it ends (then a None)."""
    try:
        while (payload := _read_frame(stream)) is not None:
            into.put(payload)
    except (OSError, ValueError):
        pass
    into.put(None)


def _reason(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class RecorderProcess:
    """:class:`~mms_twin.io.rerun_sink.RerunSink` for a file only, in a child process.

    Start it as early as the run can (its imports then overlap the run's start-up), then
    :meth:`open` it with the sink's keyword arguments once the model is known. Messages go to
    the child from a writer thread of this process: a call only queues its message (the
    trace's rows are final once sent, so they are pickled there, not copied here), the loop
    never waits on the pipe, and a Ctrl-C, which Python delivers to the main thread, never
    leaves half a message in the pipe.

    Raises
    ------
    OSError
        If the child cannot be started (the run then writes its recording itself).
    """

    viewer = None
    web_url = None
    stream_error = None

    def __init__(self) -> None:
        self._stderr = tempfile.TemporaryFile()
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "off")}
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "mms_twin.io.recorder"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=self._stderr, env=env, start_new_session=True,
        )  # fmt: skip
        self._replies: queue.Queue = queue.Queue()
        self._outbox: queue.Queue = queue.Queue()
        self._write_error: str | None = None
        threading.Thread(target=_pump, args=(self._proc.stdout, self._replies), daemon=True,
                         name="mms-twin recorder replies").start()  # fmt: skip
        self._writer = threading.Thread(target=self._write_all, daemon=True, name="mms-twin recorder writer")
        self._writer.start()
        self._partial: Path | None = None
        self._closed = False
        self.cpu_time = 0.0
        """s of the child's CPU time (every thread) from :meth:`open` to :meth:`close`."""

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self._proc.pid

    # -- the sink's methods ------------------------------------------------------------------

    def open(self, **sink_kwargs: Any) -> RecorderProcess:
        """Make the child's sink: ``RerunSink(**sink_kwargs)`` (``recording_path`` required, no
        live viewer). Returns self."""
        path = sink_kwargs.get("recording_path")
        if path is None or sink_kwargs.get("spawn") or sink_kwargs.get("connect_url") or sink_kwargs.get("web"):
            raise ValueError("RecorderProcess writes a file only: give recording_path and no live viewer")
        path = Path(path)
        self._partial = path.with_name(f".{path.name}.partial")
        self._send(("open", {**sink_kwargs, "recording_path": str(path)}))
        return self

    def send_chunk(self, trace_columns: Mapping[str, Any]) -> None:
        """:meth:`RerunSink.send_chunk` in the child; raises a failure the child reported.

        The columns must not change afterwards (trace rows do not): they are read when the
        writer thread sends them."""
        self._send(("chunk", dict(trace_columns)))

    def set_properties(self, properties: Mapping[str, Mapping[str, Any]], *, name: str | None = None) -> None:
        """:meth:`RerunSink.set_properties` in the child."""
        self._send(("properties", properties, name))

    def close(self) -> Path | None:
        """Finish the file (:meth:`RerunSink.close` in the child) and wait for the child to end.

        Raises
        ------
        RuntimeError or OSError
            The child's failure, or that it ended without finishing the file.
        """
        if self._closed:
            return None
        self._send(("close",))
        self._closed = True
        deadline = time.monotonic() + CLOSE_TIMEOUT
        while True:
            reply = self._next_reply(timeout=max(deadline - time.monotonic(), 0.0))
            if reply is None:
                self._kill()
                raise RuntimeError(self._gone("before the recording was finished"))
            if reply[0] == "closed":
                self.cpu_time = float(reply[1])
                self._outbox.put(None)  # the writer closes the child's stdin and ends
                # The file is whole and in place; the child's exit (tearing down rerun's and
                # mujoco's memory, ~15 ms) is reaped off the run's path.
                threading.Thread(target=self._proc.wait, daemon=True, name="mms-twin recorder reaper").start()
                return self._partial.with_name(self._partial.name[1:-len(".partial")]) if self._partial else None
            if reply[0] == "error":
                self._kill()
                raise OSError(reply[1])

    def abort(self) -> None:
        """Give up: the child drops the partial file and ends. Never raises."""
        self._closed = True
        self._outbox.put(("abort",))
        self._outbox.put(None)
        try:
            self._proc.wait(timeout=5.0)
        except Exception:  # noqa: BLE001 - already failing: make sure it is gone
            pass
        self._kill()
        if self._partial is not None:
            self._partial.unlink(missing_ok=True)

    # -- plumbing ---------------------------------------------------------------------------

    def _send(self, message: tuple) -> None:
        if self._closed:
            raise RuntimeError("RecorderProcess used after close()")
        reply = self._next_reply(timeout=None)  # a failure the child reported since the last call
        if reply is not None and reply[0] == "error":
            raise OSError(reply[1])
        if self._write_error is not None:
            raise RuntimeError(self._gone(self._write_error))
        self._outbox.put(message)

    def _write_all(self) -> None:
        """The writer thread: every queued message to the child, in order; ends at a None."""
        stdin = self._proc.stdin
        while (message := self._outbox.get()) is not None:
            if self._write_error is not None:
                continue
            try:
                _write_frame(stdin, message)
            except (OSError, ValueError):  # BrokenPipeError: the child is gone
                self._write_error = "while the run was sending to it"
        try:
            stdin.close()
        except OSError:
            pass

    def _next_reply(self, *, timeout: float | None) -> tuple | None:
        """The next reply; ``timeout`` None: only one already there. None when there is none
        (or the child's stdout ended)."""
        try:
            payload = self._replies.get(timeout=timeout) if timeout is not None else self._replies.get_nowait()
        except queue.Empty:
            return None
        return None if payload is None else pickle.loads(payload)

    def _gone(self, when: str) -> str:
        code = self._proc.poll()
        self._stderr.seek(0)
        tail = " ".join(self._stderr.read()[-400:].decode("utf-8", "replace").split())
        what = f"exited with code {code}" if code is not None else "stopped answering"
        return f"the recording helper process {what} {when}" + (f": {tail}" if tail else "")

    def _kill(self) -> None:
        self._outbox.put(None)
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()


# -- the child ------------------------------------------------------------------------------------


def _serve(stdin: IO[bytes], stdout: IO[bytes]) -> int:
    """The child's loop: one RerunSink fed by the run's frames until close, abort or EOF."""
    frames: queue.Queue = queue.Queue()
    # Read from the first moment, so the run never waits on a full pipe while rerun imports here.
    threading.Thread(target=_pump, args=(stdin, frames), daemon=True, name="mms-twin recorder frames").start()
    failed: str | None = None
    sink = None
    cpu_start = 0.0
    try:
        # Everything the sink will need, imported now, beside the run's start-up: rerun (the
        # sink imports it only when made), mujoco (to unpickle the model).
        import mujoco  # noqa: F401
        import rerun  # noqa: F401

        from mms_twin.io.rerun_sink import RerunSink
    except Exception as exc:  # noqa: BLE001 - said to the run at its next call
        failed = f"cannot start the recording: {_reason(exc)}"
        _write_frame(stdout, ("error", failed))
    while True:
        payload = frames.get()
        if payload is None:  # the run went away without closing: leave nothing half-written
            if sink is not None:
                sink.abort()
            return 1
        message = pickle.loads(payload)
        kind = message[0]
        if kind == "abort":
            if sink is not None:
                sink.abort()
            return 0
        if failed is not None:
            if kind == "close":
                _write_frame(stdout, ("error", failed))
                return 1
            continue
        try:
            if kind == "open":
                cpu_start = time.process_time()
                sink = RerunSink(**message[1])
            elif kind == "chunk":
                sink.send_chunk(message[1])
            elif kind == "properties":
                sink.set_properties(message[1], name=message[2])
            elif kind == "close":
                sink.close()
                _write_frame(stdout, ("closed", time.process_time() - cpu_start))
                return 0
        except Exception as exc:  # noqa: BLE001 - the run reports it and goes on without the file
            failed = _reason(exc)
            if sink is not None:
                sink.abort()
            _write_frame(stdout, ("error", failed))
            if kind == "close":
                return 1


def main() -> None:
    """Entry point of the child (``python -m mms_twin.io.recorder``): frames on stdin, replies
    on a private copy of stdout; whatever else writes to stdout (a library's print) goes to
    stderr instead, so it can never break a frame. Ends with ``os._exit``: the thread reading
    stdin may still be blocked in a read, which interpreter shutdown would wait on."""
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    code = _serve(sys.stdin.buffer, replies)
    replies.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    main()
