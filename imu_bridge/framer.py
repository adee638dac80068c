# Copyright 2026 imu_bridge developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Reassemble newline-terminated JSON messages from a byte stream.

The framer knows nothing of ROS or of JSON beyond its brackets; it only decides which bytes form
one message. It is fed whatever a read returned and yields complete candidate lines: an object
``{...}``, or a batch ``[{...},...]``.
"""

from typing import List

DEFAULT_MAX_LINE_BYTES = 65536
_STRIP = b' \t\r\n\x00\x0b\x0c'


class LineFramer:
    r"""
    Split a byte stream into JSON message lines, keeping what is not complete yet.

    Rules, in order:

    * the stream is cut at ``\n``; the last piece, without a newline yet, waits for more data;
    * a message starts at the first ``{`` of a line, or at a ``[`` that only white space
      separates from that ``{`` (a batch); anything before it is dropped (counted as discarded);
      a log line such as ``[  123][I] boot`` is therefore garbage, not a batch;
    * a line that has the start but not yet the matching last ``}`` (``]`` for a batch) is kept
      and completed by the next line(s), as a device may break one message over several lines;
    * what follows the last ``}`` (``]``) of a line is dropped (counted);
    * nothing held may exceed ``max_line_bytes``: past it the held bytes are dropped, the
      overflow is counted and the rest of that line, up to the next newline, is skipped.

    The result depends only on the bytes, never on how they were cut into reads.
    """

    def __init__(self, max_line_bytes: int = DEFAULT_MAX_LINE_BYTES) -> None:
        if max_line_bytes < 2:
            raise ValueError('max_line_bytes must be at least 2')
        self.max_line_bytes = max_line_bytes
        self.bytes_discarded = 0
        self.overflows = 0
        self._tail = bytearray()      # bytes after the last newline
        self._held = b''              # complete lines (newline kept) of an object lacking its '}'
        self._skipping = False        # an overflow: drop everything up to the next newline

    @property
    def buffered(self) -> int:
        """Return how many bytes the framer holds right now."""
        return len(self._tail) + len(self._held)

    def reset(self) -> None:
        """Forget any partial message (e.g. after the device was reopened)."""
        self.bytes_discarded += self.buffered
        self._tail.clear()
        self._held = b''
        self._skipping = False

    def feed(self, data: bytes) -> List[bytes]:
        """
        Add the bytes of one read and return the complete message lines they finish.

        :param data: bytes as read from the device, cut anywhere.
        :return: complete lines, each ``{...}`` or ``[...]``.
        """
        if b'\n' not in data:
            self._append_tail(data)
            return []
        pieces = data.split(b'\n')
        last = pieces.pop()
        out: List[bytes] = []
        first = pieces[0]
        if self._skipping:
            self.bytes_discarded += len(first)
            self._skipping = False
            pieces[0] = b''
        elif self._tail:
            self._append_tail(first)
            if self._skipping:          # that piece overflowed; its newline ends the skip
                self._skipping = False
                pieces[0] = b''
            else:
                pieces[0] = bytes(self._tail)
            self._tail.clear()
        for line in pieces:
            self._line(line, out)
        self._append_tail(last)
        return out

    def _append_tail(self, data: bytes) -> None:
        if self._skipping:
            self.bytes_discarded += len(data)
            return
        if len(self._tail) + len(self._held) + len(data) > self.max_line_bytes:
            self.overflows += 1
            self.bytes_discarded += len(self._tail) + len(self._held) + len(data)
            self._tail.clear()
            self._held = b''
            self._skipping = True
            return
        self._tail += data

    def _line(self, line: bytes, out: List[bytes]) -> None:
        if self._held:
            line = self._held + line
            self._held = b''
        if len(line) > self.max_line_bytes:
            self.overflows += 1
            self.bytes_discarded += len(line)
            return
        start = line.find(b'{')
        if start < 0:
            self.bytes_discarded += len(line.strip(_STRIP))
            return
        close = b'}'
        if start:
            bracket = line.rfind(b'[', 0, start)
            if bracket >= 0 and not line[bracket + 1:start].strip(_STRIP):
                start, close = bracket, b']'
        end = line.rfind(close)
        if end < start:
            self.bytes_discarded += len(line[:start].strip(_STRIP))
            held = line[start:] + b'\n'
            if len(held) > self.max_line_bytes:
                self.overflows += 1
                self.bytes_discarded += len(held)
            else:
                self._held = held
            return
        self.bytes_discarded += len(line[:start].strip(_STRIP)) + len(line[end + 1:].strip(_STRIP))
        out.append(line[start:end + 1])
