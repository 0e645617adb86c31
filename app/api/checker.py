"""Checking large request bodies in a child process, so that parsing and validating
them never holds the service's GIL: the event loop, the rendering and an in-process
live pipeline keep their pace whatever a client sends.

:class:`BodyChecker` (used by :class:`app.api.service.ApiService` for bodies over
``INLINE_BODY_BYTES``) keeps one worker, ``python -m app.api.checker``, started on
first use and again if it dies; requests go to it one at a time over its stdin and
stdout (4-byte length, then a pickle): ``(schema, raw)`` in, ``("ok", value)`` or
``("err", message, status, where)`` out. Only this module's own child speaks on that
pipe, so unpickling its answers is safe. Where no child can be started (a frozen
app, no interpreter), it checks on its own thread instead (the same answers, sharing
the GIL).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import pickle
import struct
import sys

from app.api.schema import RequestError, parse_json, validate

#: seconds one body's check may take before its worker is killed (then 503)
CHECK_TIMEOUT_S = 30.0


#: the checker's nice value: the lowest priority (the live pipeline's child runs at 10)
CHECKER_NICE = 19


def check_body(schema: str, raw: bytes):
    """Parse and validate (raises :class:`RequestError`): what the worker runs."""
    value = parse_json(raw, schema)
    validate(schema, value)
    return value


class BodyChecker:
    """See the module docstring. :meth:`check` runs on the service's loop; :meth:`close`
    there too (at shutdown)."""

    def __init__(self) -> None:
        self._proc = None
        self._lock: asyncio.Lock | None = None
        self._thread: concurrent.futures.ThreadPoolExecutor | None = None
        self.worker_starts = 0

    async def check(self, schema: str, raw: bytes):
        if self._lock is None:
            self._lock = asyncio.Lock()
        async with self._lock:                   # one body at a time: the worker is one process
            if self._thread is None and (self._proc is None or self._proc.returncode is not None):
                await self._start()
            if self._thread is not None:
                return await asyncio.get_running_loop().run_in_executor(self._thread, check_body, schema, raw)
            try:
                answer = await asyncio.wait_for(self._ask(schema, raw), CHECK_TIMEOUT_S)
            except (asyncio.TimeoutError, OSError, EOFError, asyncio.IncompleteReadError, pickle.UnpicklingError):
                self._kill()
                raise RequestError("the body could not be checked in time: try again", status=503,
                                   headers={"Retry-After": "1"}) from None
        if answer[0] == "ok":
            return answer[1]
        raise RequestError(answer[1], status=answer[2], where=answer[3])

    async def _ask(self, schema: str, raw: bytes):
        msg = pickle.dumps((schema, raw), protocol=pickle.HIGHEST_PROTOCOL)
        self._proc.stdin.write(struct.pack("<I", len(msg)) + msg)
        await self._proc.stdin.drain()
        n, = struct.unpack("<I", await self._proc.stdout.readexactly(4))
        return pickle.loads(await self._proc.stdout.readexactly(n))

    async def _start(self) -> None:
        try:
            self._proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "app.api.checker", stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE, limit=64 * 1024 * 1024)
            self.worker_starts += 1
        except (OSError, NotImplementedError, RuntimeError):     # no child: check on a thread of our own
            self._proc = None
            self._thread = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="api-check")

    def _kill(self) -> None:
        if self._proc is not None and self._proc.returncode is None:
            try:
                self._proc.kill()
            except ProcessLookupError:
                pass
        self._proc = None

    async def close(self) -> None:
        if self._proc is not None and self._proc.returncode is None:
            self._proc.stdin.close()
            try:
                await asyncio.wait_for(self._proc.wait(), 2.0)
            except asyncio.TimeoutError:
                self._kill()
        self._proc = None
        if self._thread is not None:
            self._thread.shutdown(wait=False, cancel_futures=True)
            self._thread = None


def _serve(stdin, stdout) -> None:
    while True:
        head = stdin.read(4)
        if len(head) < 4:
            return                               # the service closed the pipe: done
        n, = struct.unpack("<I", head)
        schema, raw = pickle.loads(stdin.read(n))
        try:
            answer = ("ok", check_body(schema, raw))
        except RequestError as exc:
            answer = ("err", str(exc), exc.status, exc.where)
        except Exception as exc:                 # noqa: BLE001 - a bug here must not kill the worker
            answer = ("err", f"the body could not be checked: {type(exc).__name__}", 500, "")
        out = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
        stdout.write(struct.pack("<I", len(out)) + out)
        stdout.flush()


if __name__ == "__main__":
    from app.system.threads import lower_process

    lower_process(CHECKER_NICE)    # a client's large bodies wait for the projection, never the other way
    _serve(sys.stdin.buffer, sys.stdout.buffer)
