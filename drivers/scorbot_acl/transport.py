"""The serial link as a thin asyncio shell over pyserial.

The port is opened only with ``serial.serial_for_url`` (a device path, a pty,
``socket://host:port``, ``spy://...``). One reader thread per open port
(``scorbot-acl-reader``) blocks in ``read`` with a short timeout and hands
every chunk to the event loop with ``call_soon_threadsafe``; writes, the
open and the close run on one worker thread of our own (``scorbot-acl-io``),
so the loop never blocks and writes keep their order. :meth:`close` stops
and joins the threads. A device path (a tty, a pty: no ``scheme://``) is
opened on the loop itself: pyserial opens it ``O_NONBLOCK`` (well under a
millisecond), and a hand-off to a thread and back costs several
milliseconds on a loaded machine -- time an abort owed across an outage
must not wait (and a port polled while it is missing costs no thread).

Writes are paced at the line's rate: at most ``write_ahead_bytes`` are ever
handed to the OS ahead of what the line has carried (bytes take ``10/baud``
seconds each, 8N1). A long pipelined write therefore waits in our process,
not in the kernel's or the UART's buffer, where nothing could take it back.

:meth:`SerialTransport.write_urgent` (the abort) does not queue behind that
thread: it runs on a thread of its own (``scorbot-acl-urgent``), drops the
ordinary writes not yet made, discards what the OS has not sent yet
(``reset_output_buffer``, i.e. ``tcflush``), and writes at once; it waits
for an ordinary write in progress at most ``_URGENT_LOCK_S``. When no
ordinary write holds the line and the port is a plain device or pty, the
urgent bytes are written on the loop's own thread, non-blocking (what the
OS does not take at once goes on the urgent thread): no hand-off delays them.

A write times out when the line takes nothing for ``write_timeout_s`` (held
by XOFF, say), not counting a time the process stood still: pyserial's own
write timeout counts the wall clock, so a write the OS took whole in a
process stopped (SIGSTOP) for longer than the timeout is reported as timed
out although its bytes went out. A plain device or pty is therefore written
here, non-blocking on its file descriptor (:meth:`SerialTransport._send`);
other ports (``socket://``, ``spy://``) keep pyserial's write.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import serial

from scorbot_acl.errors import AclIOError, DriverUnavailable

#: How long a blocking read waits before checking the stop flag (s).
_READ_POLL_S = 0.05
#: Longest wait of an urgent write for an ordinary write in progress (s); after
#: it the urgent bytes go out anyway (the ordinary write is stuck on the line).
_URGENT_LOCK_S = 0.02
#: A paced write waits until this many bytes have room on the line (fewer wake-ups).
_PACED_CHUNK = 8
#: A write with no room on the line looks again after this long (s).
_WRITE_WAIT_S = 0.05
#: A stretch this long between two looks of one write is the process standing still
#: (SIGSTOP, a stall), not the line's time: it is not counted against the timeout (s).
_PAUSE_GAP_S = 0.5


class SerialTransport:
    """An open serial port with a reader thread; create with :meth:`open`."""

    def __init__(
        self,
        port: Any,
        loop: asyncio.AbstractEventLoop,
        executor: ThreadPoolExecutor,
        on_data: Callable[[bytes], None],
        on_error: Callable[[BaseException], None],
        byte_s: float,
        write_ahead_bytes: int,
        write_timeout_s: float,
    ) -> None:
        self._port = port
        self._write_timeout_s = write_timeout_s
        self._loop = loop
        self._executor = executor
        self._on_data = on_data
        self._on_error = on_error
        self._stop = threading.Event()
        self._byte_s = byte_s
        self._ahead = write_ahead_bytes
        self._line_free_at = 0.0  # monotonic time the bytes handed to the OS have left
        self._urgent_flag = threading.Event()  # wakes a paced write to give way
        self._write_lock = threading.Lock()
        self._generation = 0  # bumped by write_urgent: older ordinary writes are dropped
        self._urgent = ThreadPoolExecutor(max_workers=1, thread_name_prefix="scorbot-acl-urgent")
        self._closed = False
        self.bytes_written = 0
        self.bytes_read = 0
        self._thread = threading.Thread(target=self._read_loop, name="scorbot-acl-reader")
        self._thread.daemon = True

    @classmethod
    async def open(
        cls,
        url: str,
        *,
        baud: int,
        xonxoff: bool,
        write_timeout_s: float,
        on_data: Callable[[bytes], None],
        on_error: Callable[[BaseException], None],
        write_ahead_bytes: int = 12,
    ) -> SerialTransport:
        """Open ``url`` (8N1) and start reading; writes keep ``write_ahead_bytes`` ahead.

        Raises:
            DriverUnavailable: the port cannot be opened.
        """
        loop = asyncio.get_running_loop()
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="scorbot-acl-io")

        def _open() -> Any:
            return serial.serial_for_url(
                url,
                baudrate=baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                xonxoff=xonxoff,
                rtscts=False,
                timeout=_READ_POLL_S,
                write_timeout=write_timeout_s,
            )

        try:
            if "://" in url:
                port = await loop.run_in_executor(executor, _open)  # may connect a socket
            else:
                port = _open()  # O_NONBLOCK: no wait (module docstring)
        except (serial.SerialException, OSError, ValueError) as exc:
            executor.shutdown(wait=False)
            raise DriverUnavailable(f"cannot open serial port {url!r}: {exc}") from exc
        except BaseException:
            executor.shutdown(wait=False)
            raise
        transport = cls(
            port, loop, executor, on_data, on_error, 10.0 / baud, write_ahead_bytes, write_timeout_s
        )
        transport._thread.start()
        return transport

    def _read_loop(self) -> None:
        port = self._port
        while not self._stop.is_set():
            try:
                data = port.read(max(1, port.in_waiting))
            except Exception as exc:  # handed to the loop, which raises AclIOError
                if not self._stop.is_set():
                    self._post(self._on_error, exc)
                return
            if data:
                self.bytes_read += len(data)
                self._post(self._on_data, bytes(data))

    def _send(self, data: bytes) -> None:
        """Hand all of ``data`` to the OS, on the calling (I/O) thread.

        Raises serial.SerialTimeoutException when the line takes nothing for
        the write timeout, a pause of the process not counted (module
        docstring), and serial.SerialException when the write fails.
        """
        if type(self._port) is not serial.Serial:  # socket://, spy://, ...: pyserial's own
            self._port.write(data)
            return
        fd = self._port.fd
        rest = memoryview(data)
        last = time.monotonic()
        deadline = last + self._write_timeout_s
        while True:
            try:
                rest = rest[os.write(fd, rest) :]
            except BlockingIOError:
                pass
            except OSError as exc:
                raise serial.SerialException(f"write failed: {exc}") from exc
            if not rest:
                return
            select.select([], [fd], [], _WRITE_WAIT_S)
            now = time.monotonic()
            if now - last > _PAUSE_GAP_S:
                deadline += now - last
            last = now
            if now > deadline:
                raise serial.SerialTimeoutException("Write timeout")

    def _post(self, callback: Callable[[Any], None], arg: Any) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody listens
            self._loop.call_soon_threadsafe(callback, arg)

    async def write(self, data: bytes) -> bool:
        """Write ``data`` (on the I/O thread); False if an urgent write dropped it first.

        Raises:
            AclIOError: the write failed or timed out (e.g. held by XOFF).
        """
        if self._closed:
            raise AclIOError("write on a closed port")
        generation = self._generation

        def _write() -> bool:
            sent = 0
            while sent < len(data):
                with self._write_lock:
                    if self._generation != generation:
                        return False  # an urgent write came first: the rest is dropped
                    now = time.monotonic()
                    queued = max(0.0, self._line_free_at - now) / self._byte_s
                    room = int(self._ahead - queued)
                    if room >= 1:
                        piece = data[sent : sent + room]
                        self._send(piece)
                        sent += len(piece)
                        start = max(self._line_free_at, now)
                        self._line_free_at = start + len(piece) * self._byte_s
                        continue
                # The line is full: wait (outside the lock, and woken by an urgent
                # write) until a few bytes have room, so as not to wake per byte.
                # (half the write-ahead at most: the rest keeps the line busy meanwhile)
                wanted = max(1, min(_PACED_CHUNK, self._ahead // 2))
                self._urgent_flag.wait((queued - self._ahead + wanted) * self._byte_s)
            return True

        try:
            written = await self._loop.run_in_executor(self._executor, _write)
        except (serial.SerialException, OSError) as exc:
            raise AclIOError(f"serial write failed: {exc}") from exc
        if written:
            self.bytes_written += len(data)
        return written

    def note_line_drained(self) -> None:
        """Every byte written so far has reached the other end (all its replies are in).

        Pacing assumes bytes leave at the line rate from when they were written;
        a reply proves they are gone already, so the next write is not held back.
        """
        self._line_free_at = min(self._line_free_at, time.monotonic())

    async def write_urgent(self, data: bytes) -> tuple[float, str | None]:
        """Write ``data`` ahead of everything not yet sent (see the module docstring).

        Returns:
            When the write returned (``time.monotonic()``), and why the unsent
            output could not be discarded (None when it was).

        Raises:
            AclIOError: the write failed or timed out.
        """
        if self._closed:
            raise AclIOError("write on a closed port")
        self._generation += 1
        self._urgent_flag.set()
        inline = self._write_inline(data)
        if inline is not None:
            written_at, flush_error, rest = inline
            if not rest:
                return written_at, flush_error
            data = rest  # the OS took part of it: the rest waits on the urgent thread

        def _urgent() -> tuple[float, str | None]:
            locked = self._write_lock.acquire(timeout=_URGENT_LOCK_S)
            self._urgent_flag.clear()
            try:
                flush_error: str | None = None
                try:
                    self._port.reset_output_buffer()
                except Exception as exc:  # e.g. termios.error; reported to the caller
                    flush_error = f"{type(exc).__name__}: {exc}"
                self._send(data)
                now = time.monotonic()
                self._line_free_at = now + len(data) * self._byte_s  # what was queued is gone
                return now, flush_error
            finally:
                if locked:
                    self._write_lock.release()

        try:
            result = await self._loop.run_in_executor(self._urgent, _urgent)
        except (serial.SerialException, OSError) as exc:
            raise AclIOError(f"serial write failed: {exc}") from exc
        self.bytes_written += len(data)
        return result

    def write_urgent_now(self, data: bytes) -> tuple[float, str | None, bytes] | None:
        """The urgent write's first step, on the calling thread: ordinary writes not
        yet made are dropped, and ``data`` is flushed and written non-blocking if no
        ordinary write holds the line and the port is a plain device or pty.

        Returns None when it could not try (:meth:`write_urgent` then writes it all),
        else when it returned, why the flush failed (or None), and what the OS did
        not take (for :meth:`write_urgent`).

        Raises:
            AclIOError: the port is closed or the write failed.
        """
        if self._closed:
            raise AclIOError("write on a closed port")
        self._generation += 1
        self._urgent_flag.set()
        return self._write_inline(data)

    def _write_inline(self, data: bytes) -> tuple[float, str | None, bytes] | None:
        """Flush and write ``data`` on the calling thread, non-blocking, if no ordinary
        write holds the line and the port is a plain device or pty.

        Returns None when it could not try (the urgent thread writes it all), else
        when it returned, why the flush failed (or None), and what the OS did not
        take.

        Raises:
            AclIOError: the write failed.
        """
        if type(self._port) is not serial.Serial or not self._write_lock.acquire(blocking=False):
            return None
        try:
            self._urgent_flag.clear()
            flush_error: str | None = None
            try:
                self._port.reset_output_buffer()
            except Exception as exc:  # e.g. termios.error; reported to the caller
                flush_error = f"{type(exc).__name__}: {exc}"
            try:
                taken = os.write(self._port.fd, data)
            except BlockingIOError:
                taken = 0
            except OSError as exc:
                raise AclIOError(f"serial write failed: {exc}") from exc
            now = time.monotonic()
            self._line_free_at = now + taken * self._byte_s  # what was queued is gone
            self.bytes_written += taken
            return now, flush_error, data[taken:]
        finally:
            self._write_lock.release()

    async def close(self) -> None:
        """Stop the reader, close the port, end the I/O thread (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()

        def _shutdown() -> None:
            self._thread.join()
            with contextlib.suppress(Exception):
                self._port.close()

        try:
            await self._loop.run_in_executor(self._executor, _shutdown)
        finally:
            self._executor.shutdown(wait=False)
            self._urgent.shutdown(wait=False)
