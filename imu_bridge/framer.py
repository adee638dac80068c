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
Reassemble JSON messages from a byte stream, by brace depth.

The framer knows nothing of ROS, and of JSON only its brackets and strings; it decides which
bytes form one message. It is fed whatever a read returned and yields each complete message as
soon as its brackets balance: an object ``{...}``, or a batch ``[{...},...]``, whether it came
on one line, pretty-printed over many, or run together with the next one on the same line.
"""

import re
from typing import Dict, List, Optional, Tuple

DEFAULT_MAX_LINE_BYTES = 65536
_WHITE = b' \t\r\n\x00\x0b\x0c'
_AFTER_WHITE = re.compile(rb'[ \t\r\n\x00\x0b\x0c]*')
_START = re.compile(rb'[{\[]')
_CLOSERS = re.compile(rb'[}\]]')


def _balanced(depth: int) -> bytes:
    # The scanner's common case, for the `re` engine: one bracketed value nested at most `depth`
    # deep, its strings complete and on one line, no line inside it that starts with a bracket.
    # Wherever this matches, LineFramer._scan ends the message at the same byte (the property
    # tests hold the two together); where it does not, the scanner decides.
    # Returned without its opening bracket: a batch's white space after '[' is not matched.
    other = rb'[^{}\[\]"\n]++|\n(?![{\[])'
    string = rb'"(?:[^"\\\n]++|\\[^\n])*+"'
    inside = rb'(?:' + other + rb'|' + string + rb')*+[}\]]'
    for _ in range(depth - 1):
        inside = rb'(?:' + other + rb'|' + string + rb'|[{\[]' + inside + rb')*+[}\]]'
    return inside


FAST_DEPTH = 6
_INSIDE = _balanced(FAST_DEPTH)
_VALUE = re.compile(rb'[{\[]' + _INSIDE)     # a message from its first bracket
_BATCH = re.compile(_INSIDE)                 # a batch from its first '{' (after '[' and space)
_RETRY_BYTES = 4096     # a held message longer than this is scanned, not matched again per read


# The commonest reads of all are whole lines, ``{...}\n``, and the first part of one. What the
# framer must do with such a line depends only on its skeleton (its brackets, quotes and
# backslashes), which one firmware repeats line after line: the verdict per skeleton is kept, so
# such a line costs a split, a translate and a lookup instead of a match.
_NOT_SKELETON = bytes(b for b in range(256) if b not in b'{}[]"\\\n')
_OTHER, _WHOLE, _OPEN = 0, 1, 2
_SKELETONS: Dict[bytes, int] = {}
_SKELETONS_KEPT = 256            # skeletons remembered (each at most _SKELETON_BYTES long)
_SKELETON_BYTES = 512


def _skeleton_kind(skeleton: bytes) -> int:
    """
    Tell what a piece of one line that starts with ``{`` is, from its skeleton.

    :return: ``_WHOLE`` when it is one message that ends at its last byte, ``_OPEN`` when it is
        the start of one message, still open, and ``_OTHER`` for anything else (the general
        path decides).
    """
    if b'\\' in skeleton or b'\n' in skeleton:
        return _OTHER                # an escape needs the byte it escapes
    depth = 0
    in_string = False
    last = len(skeleton) - 1
    for i in range(last + 1):
        byte = skeleton[i]
        if byte == 0x22:
            in_string = not in_string
        elif in_string:
            continue
        elif byte == 0x7b or byte == 0x5b:
            depth += 1
        else:
            depth -= 1
            if depth == 0:
                return _WHOLE if i == last else _OTHER
    return _OPEN


def _kind(data: bytes) -> int:
    """Return :func:`_skeleton_kind` of ``data`` (which starts with ``{``), from the cache."""
    skeleton = data.translate(None, _NOT_SKELETON)
    kind = _SKELETONS.get(skeleton)
    if kind is None:
        kind = _skeleton_kind(skeleton)
        if len(skeleton) <= _SKELETON_BYTES and len(_SKELETONS) < _SKELETONS_KEPT:
            _SKELETONS[skeleton] = kind
    return kind


def _visible(data: bytes) -> int:
    """Return how many bytes of ``data`` are not white space (what garbage counts)."""
    return len(data.translate(None, _WHITE))


class LineFramer:
    r"""
    Split a byte stream into JSON messages, keeping what is not complete yet.

    Rules:

    * a message starts at a ``{``, or at a ``[`` that only white space separates from a ``{``
      (a batch; the white space is left out of the message); anything else between messages is
      garbage, dropped and counted (``bytes_discarded``, white space not counted); a log line
      such as ``[  123][I] boot`` is garbage, not a batch;
    * a message ends where its brackets balance, ``{`` and ``[`` against ``}`` and ``]``,
      outside strings (``"..."`` with ``\`` escapes); newlines inside it are kept, so a
      pretty-printed message frames whole, and a second message on the same line is a message
      of its own;
    * a message that cannot be complete is cut and dropped (counted in ``truncated``): a string
      that reaches a newline (JSON strings hold none), or a line that starts with ``{`` or ``[``
      while a message is open, unless JSON expects a value there (after ``:``, ``[`` or a
      ``,`` inside an array). A board that resets mid-message therefore costs that message only;
      indented (pretty-printed) output never starts an inner line with a bracket;
    * nothing held may exceed ``max_line_bytes``: a longer message is dropped (counted in
      ``overflows``) up to its end, as the rules above find it.

    The result depends only on the bytes, never on how they were cut into reads.
    """

    def __init__(self, max_line_bytes: int = DEFAULT_MAX_LINE_BYTES) -> None:
        if max_line_bytes < 2:
            raise ValueError('max_line_bytes must be at least 2')
        self.max_line_bytes = max_line_bytes
        self.bytes_discarded = 0
        self.overflows = 0
        self.truncated = 0
        self._held = bytearray()   # the open message, from its first bracket
        self._bracket = False      # the last read ended in a '[' (and white space): a batch?
        # The scan of the open message, once the fast match could not end it: the offset in
        # _held up to which it was scanned, its open brackets, whether inside a string,
        # after a '\', the last byte that was not white space. None: only matched so far.
        self._scan: Optional[list] = None
        self._dropping = False     # the open message overflowed: scanned to its end, not kept

    @property
    def buffered(self) -> int:
        """Return how many bytes the framer holds right now."""
        return len(self._held) + self._bracket

    def reset(self) -> None:
        """Forget any partial message (e.g. after the device was reopened)."""
        self.bytes_discarded += _visible(bytes(self._held)) + self._bracket
        self._held.clear()
        self._bracket = False
        self._scan = None
        self._dropping = False

    def feed(self, data: bytes) -> List[bytes]:
        """
        Add the bytes of one read and return the complete messages they finish.

        :param data: bytes as read from the device, cut anywhere.
        :return: complete messages, each ``{...}`` or ``[{...}...]``, in order.
        """
        out: List[bytes] = []
        if self._bracket:
            data = data[_AFTER_WHITE.match(data).end():]
            if not data:
                return out
            self._bracket = False
            if data[0] == 0x7b:             # '{': a batch after all
                data = b'[' + data
            else:
                self.bytes_discarded += 1
        elif self._scan is not None:
            data = self._continue(data, out)
        elif self._held:
            if len(self._held) + len(data) > _RETRY_BYTES or not _CLOSERS.search(data):
                self._scan = [0, [], False, False, 0]
                data = self._continue(data, out)
            else:                            # short and may end here: match it again, whole
                data = bytes(self._held) + data
                self._held.clear()
        self._frame(data, out)
        return out

    def _frame(self, buf: bytes, out: List[bytes]) -> None:
        """Frame ``buf`` from the start, with no message open."""
        limit = self.max_line_bytes
        # Whole lines, each one message, and perhaps the start of one: split, and look up.
        lines = buf.split(b'\n')
        last = lines.pop()
        for i, line in enumerate(lines):
            if line[-1:] == b'\r':
                line = line[:-1]
            if line[:1] == b'{' and line[-1:] == b'}' and len(line) <= limit and \
                    _kind(line) == _WHOLE:
                out.append(line)
            elif line.translate(None, _WHITE):          # anything else: the general path
                buf = b'\n'.join(lines[i:] + [last])
                break
        else:
            if last[:1] == b'{' and len(last) <= min(_RETRY_BYTES, limit) and \
                    _kind(last) == _OPEN:
                self._held += last
                return
            buf = last
        size = len(buf)
        pos = 0
        while pos < size:
            found = _START.search(buf, pos)
            if found is None:
                self.bytes_discarded += _visible(buf[pos:])
                return
            start = found.start()
            if start > pos:
                self.bytes_discarded += _visible(buf[pos:start])
            if buf[start] == 0x5b:          # '[': a batch only when a '{' follows its white space
                brace = _AFTER_WHITE.match(buf, start + 1).end()
                if brace == size:
                    self._bracket = True
                    return
                if buf[brace] != 0x7b:
                    self.bytes_discarded += 1
                    pos = start + 1
                    continue
                match = _BATCH.match(buf, brace)
            else:
                brace = start
                match = _VALUE.match(buf, start)
            if match is not None:
                end = match.end()
                message = buf[start:end] if brace == start else b'[' + buf[brace:end]
                if len(message) > limit:
                    self.overflows += 1
                    self.bytes_discarded += _visible(message)
                else:
                    out.append(message)
                pos = end
                continue
            # Not ended by the fast match: incomplete, or a case for the scanner. Hold the rest
            # (a batch from its '['); scan it unless it is short and may still be matched.
            if brace > start:
                self._held += b'['
            self._held += buf[brace:]
            if buf.find(b'\n', brace) < 0 and len(self._held) <= min(_RETRY_BYTES, limit):
                return
            self._scan = [0, [], False, False, 0]
            buf = self._continue(b'', out)
            pos = 0
            size = len(buf)

    def _continue(self, data: bytes, out: List[bytes]) -> bytes:
        """Scan the open message on with ``data``; return the bytes after its end, if it ends."""
        held = self._held
        held += data
        end = self._scan_held()
        if end is None:
            if self._dropping or len(held) > self.max_line_bytes:
                if not self._dropping:
                    self.overflows += 1
                    self._dropping = True
                keep = self._scan[0]         # a newline whose next byte is not here yet
                self.bytes_discarded += _visible(bytes(held[:keep]))
                del held[:keep]
                self._scan[0] = 0
            return b''
        kind, at = end
        message = bytes(held[:at])
        rest = bytes(held[at:])
        held.clear()
        self._scan = None
        dropping, self._dropping = self._dropping, False
        if dropping or len(message) > self.max_line_bytes:
            if not dropping:
                self.overflows += 1
            self.bytes_discarded += _visible(message)
        elif kind == 'cut':
            self.truncated += 1
            self.bytes_discarded += _visible(message)
        else:
            out.append(message)
        return rest

    def _scan_held(self) -> Optional[Tuple[str, int]]:
        """
        Scan the open message on from where the last scan stopped.

        :return: ``('end', n)`` when its first ``n`` bytes are the message, ``('cut', n)`` when
            they are a message that cannot be complete, or None when it goes on past the held
            bytes.
        """
        held = self._held
        scan = self._scan
        i, open_, in_string, escaped, last = scan
        size = len(held)
        while i < size:
            byte = held[i]
            if byte == 0x0a:                 # '\n'
                if in_string:
                    return 'cut', i
                if i + 1 == size:            # what follows the newline decides: wait for it
                    break
                after = held[i + 1]
                if (after == 0x7b or after == 0x5b) and not (
                        last == 0x3a or last == 0x5b or last == 0x2c and open_[-1] == 0x5b):
                    return 'cut', i + 1      # not after ':', '[', or ',' in an array
            elif in_string:
                if escaped:
                    escaped = False
                elif byte == 0x5c:           # '\\'
                    escaped = True
                elif byte == 0x22:           # '"'
                    in_string = False
            elif byte == 0x22:
                in_string = True
            elif byte == 0x7b or byte == 0x5b:
                open_.append(byte)
            elif byte == 0x7d or byte == 0x5d:
                open_.pop()
                if not open_:
                    return 'end', i + 1
            if byte not in _WHITE:
                last = byte
            i += 1
        scan[:] = [i, open_, in_string, escaped, last]
        return None
