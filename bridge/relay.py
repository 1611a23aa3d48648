"""A fault-injecting TCP relay (asyncio) for tests and ``bench faults``.

``tc netem`` is not available on every kernel; this relay sits between a Zenoh peer and the
endpoint it connects to, and can, on command and while running:

- ``delay(seconds, jitter)``: hold every chunk for a delay (plus uniform jitter) each way;
- ``stall()`` / ``resume()``: stop forwarding (bytes queue up) and start again;
- ``cut()``: close every connection and refuse new ones until ``restore()``.

It runs its own event loop in a thread; the methods are thread-safe.
"""

from __future__ import annotations

import asyncio
import random
import threading


class FaultRelay:
    def __init__(self, listen_port: int, target_port: int, host: str = "127.0.0.1") -> None:
        self.host, self.listen_port, self.target_port = host, listen_port, target_port
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._server: asyncio.AbstractServer | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._delay = 0.0
        self._jitter = 0.0
        self._flowing = asyncio.Event()
        self._cut = False
        self.connections = 0

    def start(self) -> FaultRelay:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(5)
        return self

    async def _start(self) -> None:
        self._flowing.set()
        self._server = await asyncio.start_server(self._accept, self.host, self.listen_port)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._cut:
            writer.close()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(self.host, self.target_port)
        except OSError:
            writer.close()
            return
        self.connections += 1
        self._writers |= {writer, up_writer}
        try:
            await asyncio.gather(self._pipe(reader, up_writer), self._pipe(up_reader, writer), return_exceptions=True)
        except asyncio.CancelledError:
            # close() cancels every task. Python 3.11's stream server asks a cancelled
            # connection task for its exception and logs a traceback, so end it quietly.
            return

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                await self._flowing.wait()
                if self._delay or self._jitter:
                    await asyncio.sleep(self._delay + random.random() * self._jitter)
                if self._cut:
                    break
                writer.write(data)
                await writer.drain()
        finally:
            self._writers.discard(writer)
            writer.close()

    def _call(self, fn) -> None:
        self._loop.call_soon_threadsafe(fn)

    def delay(self, seconds: float, jitter: float = 0.0) -> None:
        def set_delay() -> None:
            self._delay, self._jitter = seconds, jitter

        self._call(set_delay)

    def stall(self) -> None:
        self._call(self._flowing.clear)

    def resume(self) -> None:
        self._call(self._flowing.set)

    def cut(self) -> None:
        def do_cut() -> None:
            self._cut = True
            for w in list(self._writers):
                w.close()
            self._writers.clear()

        self._call(do_cut)

    def restore(self) -> None:
        def undo() -> None:
            self._cut = False

        self._call(undo)

    def close(self) -> None:
        async def stop() -> None:
            self._cut = True
            for w in list(self._writers):
                w.close()
            if self._server is not None:
                self._server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(stop(), self._loop).result(5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
