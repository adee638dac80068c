"""
The serial path: open a tty with pyserial and read it on a background thread.

No ROS here. The reader hands every complete line (see :class:`LineFramer`) to ``on_line`` with
the time the bytes were read, and reports the state of the link to ``on_link``. A lost
device (read error, unplugged USB adapter, closed pty) is reopened at the same path with an
exponential backoff until :meth:`SerialLink.stop` is called.
"""

import errno
import threading
import time
from typing import Callable, Optional

import serial

from .errors import TransportError
from .framer import LineFramer

LineSink = Callable[[bytes, int], None]
LinkSink = Callable[[bool, str], None]


class SerialLink:
    """One serial device: open/close, a stoppable reader thread, and writes."""

    def __init__(self, port: str, baud_rate: int, framer: LineFramer, on_line: LineSink,
                 on_link: LinkSink, logger, backoff_min: float = 0.1,
                 backoff_max: float = 2.0) -> None:
        self.port = port
        self.baud_rate = baud_rate
        self.framer = framer
        self.backoff_min = backoff_min
        self.backoff_max = backoff_max
        self._on_line = on_line
        self._on_link = on_link
        self._log = logger
        self._serial: Optional[serial.Serial] = None
        self._lock = threading.Lock()        # guards _serial between reader, writer and closer
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self.reconnects = 0

    # -- device -------------------------------------------------------------------------------
    def open_port(self) -> None:
        """
        Open the device, raw, exclusive, with blocking reads that :meth:`stop` can cancel.

        :raises TransportError: when the device cannot be opened, with the reason.
        """
        with self._lock:
            if self._serial is not None:
                return
            self._serial = self._new_port()
        self._on_link(True, f'{self.port} open at {self.baud_rate} baud')

    def _new_port(self) -> serial.Serial:
        try:
            return serial.Serial(self.port, self.baud_rate, timeout=None, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise TransportError(f'cannot open serial port {self.port}: {_reason(exc)}') from None

    def is_open(self) -> bool:
        """Return whether the device is open now."""
        return self._serial is not None

    def close(self) -> None:
        """Stop reading and close the device; safe to call in any state."""
        self.stop()
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def write(self, data: bytes) -> int:
        """
        Write bytes to the device.

        :return: the number of bytes written.
        :raises TransportError: when the device is not open or the write fails.
        """
        with self._lock:
            if self._serial is None:
                raise TransportError(f'serial port {self.port} is not open')
            try:
                return self._serial.write(data) or 0
            except (serial.SerialException, OSError) as exc:
                raise TransportError(f'write to {self.port} failed: {_reason(exc)}') from None

    # -- reader -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the reader thread (idempotent)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f'imu-serial-{self.port}',
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the reader thread at once (its blocking read is cancelled) and join it."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        port = self._serial
        if port is not None:
            try:
                port.cancel_read()
            except (serial.SerialException, OSError, AttributeError):
                pass
        thread.join()
        self._thread = None

    @property
    def reading(self) -> bool:
        """Return whether the reader thread runs."""
        return self._thread is not None

    def _run(self) -> None:
        delay = self.backoff_min
        while not self._stop.is_set():
            port = self._serial
            if port is None:
                if self._stop.wait(delay):
                    break
                delay = min(delay * 2.0, self.backoff_max)
                self._guarded(self._reopen)
                continue
            try:
                data = port.read(port.in_waiting or 1)
            except Exception as exc:        # pyserial raises SerialException, OSError, TypeError
                if self._stop.is_set():
                    break
                self._guarded(self._lost, port, exc)
                delay = self.backoff_min
                continue
            if data:
                stamp = time.time_ns()
                self._guarded(self._deliver, data, stamp)

    def _deliver(self, data: bytes, stamp: int) -> None:
        for line in self.framer.feed(data):
            self._on_line(line, stamp)

    def _guarded(self, function, *args) -> None:
        # Nothing raised by a handler may end the reader: the device must keep being read.
        try:
            function(*args)
        except Exception as exc:    # noqa: B902
            self._log.error(f'serial reader: {function.__name__} failed: {exc!r}')

    def _lost(self, port: serial.Serial, exc: BaseException) -> None:
        with self._lock:
            if self._serial is port:
                self._close_locked()
        self.framer.reset()
        self._on_link(False, f'serial device {self.port} lost ({_reason(exc)}); reopening')

    def _reopen(self) -> None:
        with self._lock:
            if self._serial is not None or self._stop.is_set():
                return
            try:
                self._serial = self._new_port()
            except TransportError:
                return
        self.reconnects += 1
        self._on_link(True, f'serial device {self.port} back')


_ERRNO_HINTS = {
    errno.ENOENT: 'no such device (is the board plugged in? check the path)',
    errno.EACCES: "permission denied (add your user to the 'dialout' group, then log in again)",
    errno.EBUSY: 'device busy (another program has it open)',
    errno.EAGAIN: 'device in use (another program holds an exclusive lock on it)',
    errno.EIO: 'input/output error (device unplugged?)',
    errno.ENXIO: 'no such device or address (device unplugged?)',
}


def _reason(exc: BaseException) -> str:
    code = getattr(exc, 'errno', None)
    if code in _ERRNO_HINTS:
        return _ERRNO_HINTS[code]
    return str(exc) or type(exc).__name__
