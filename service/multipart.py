"""A streaming ``multipart/form-data`` reader for the upload routes, built for cost per byte.

Every submit streams its whole scan through here, so the part bodies are never looked at byte by byte
in Python: each chunk the server hands over is searched for the delimiter with ``bytes.find`` (C), and
the bytes between delimiters go to the handler as memoryview slices of that chunk (no copy). Only the
small things are buffered: a part's header block (bounded: :data:`MAX_HEADER_LINES` lines of at most
:data:`MAX_HEADER_LINE` bytes), the few bytes at the end of a chunk that may begin a delimiter
completed by the next chunk (at most the delimiter's length + 1), and a part's first bytes while they
may still be a delimiter sharing the CRLF that ended its headers (at most the boundary's length + 3).

What it accepts is what python-multipart 0.0.37's ``MultipartParser`` (the parser the API used before)
accepts, and it refuses what that parser refuses at the same byte (``tests/test_multipart.py`` feeds both
the same bodies in the same chunks; a later python-multipart must pass that test before the dependency's
bound moves): leading CR/LF before the first delimiter; the first delimiter line exactly ``--boundary``
then CRLF or transport padding (spaces/tabs, then CRLF), or ``--boundary--`` (an empty form); header
lines ``name: value`` with a token name (leading spaces of the value skipped) and no CR or LF but their
CRLF, at most :data:`MAX_HEADER_LINES` of at most :data:`MAX_HEADER_LINE` bytes; after a later delimiter
CRLF (next part), ``--`` (the end: the epilogue is ignored) or transport padding; a delimiter followed by
anything else is part data. The CRLF that ends a part's headers may also begin the next delimiter (a part
with headers and no body, RFC 2046 5.1.1): part data that starts with ``--boundary`` and then CRLF, ``--``
or padding is that delimiter, the part empty. Anything malformed raises :class:`MultipartError`, which
the API answers 400.

Two places are stricter than python-multipart: anything but CR/LF before the first delimiter (a preamble)
is refused at its first byte (python-multipart skips a preamble up to the first delimiter, RFC 2046 5.1.1,
and refuses in ``finalize`` a body that has none; no client of the upload routes sends one), and a body
that ends before its closing delimiter is refused by :meth:`MultipartReader.close` (python-multipart ends
there silently, so a truncated upload would become a job on the part of the file that arrived).

Header parameters (``Content-Disposition``'s name and filename, the request's boundary) are parsed by
:func:`parse_options_header` (python-multipart's, unchanged: quoted or plain values, no RFC 2231 forms).
"""

from __future__ import annotations

import re
from typing import Protocol

from python_multipart.multipart import parse_options_header

__all__ = ["MultipartError", "MultipartHandler", "MultipartReader", "boundary_of", "parse_options_header"]

MAX_BOUNDARY = 256  # python-multipart's MAX_BOUNDARY_LENGTH
MAX_HEADER_LINES = 8  # per part, as python-multipart's defaults
MAX_HEADER_LINE = 4096 + 128  # bytes of one header line, its CRLF not counted
_HEADER_BLOCK_CAP = MAX_HEADER_LINES * (MAX_HEADER_LINE + 2) + 2  # the largest valid block, blank line included
_TOKEN = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789!#$%&'*+-.^_`|~"
_PADDING = re.compile(rb"[ \t]*")
_LEADING_NEWLINES = re.compile(rb"[\r\n]*")
_CR, _LF, _HYPHEN, _SPACE, _TAB = 13, 10, 45, 32, 9

_PREAMBLE, _HEADERS, _PART_START, _DATA, _PADDING_WS, _PADDING_LF, _END = range(7)


class MultipartError(ValueError):
    """The body is not well-formed multipart."""


class MultipartHandler(Protocol):
    def part_begin(self, headers: dict[str, bytes]) -> None: ...
    def part_data(self, data: memoryview) -> None: ...
    def part_end(self) -> None: ...


def boundary_of(content_type: str) -> bytes | None:
    """The boundary of a ``multipart/form-data`` Content-Type (quoted or not), else None."""
    ctype, params = parse_options_header(content_type)
    if ctype != b"multipart/form-data":
        return None
    return params.get(b"boundary") or None


class MultipartReader:
    """Push parser: :meth:`feed` each chunk of the body in order, then :meth:`close`. The handler's
    ``part_begin`` gets each part's headers (names lower-cased, values as sent), ``part_data`` its body in
    pieces (memoryviews valid only during the call), ``part_end`` its end. Exceptions the handler raises
    pass through."""

    def __init__(self, boundary: bytes, handler: MultipartHandler):
        if not boundary or len(boundary) > MAX_BOUNDARY or b"\r" in boundary or b"\n" in boundary:
            raise MultipartError("bad boundary")
        self._delim = b"\r\n--" + boundary
        self._first = self._delim[2:]
        self._h = handler
        self._state = _PREAMBLE
        self._buf = b""  # the first delimiter line, or a part's first bytes, so far (small, bounded)
        self._hbuf = bytearray()  # a header block that spans chunks, so far (bounded)
        self._hscan = 0  # where in _hbuf the first unchecked header line starts
        self._hlines = 0  # complete header lines before _hscan
        self._carry = b""  # in part data: a chunk's tail that may start a delimiter
        self._open = False  # a part has begun and not ended (so a delimiter's padding ends it)

    @property
    def done(self) -> bool:
        """Whether the closing delimiter has been read."""
        return self._state == _END

    def feed(self, chunk: bytes) -> None:
        n = len(chunk)
        pos = 0
        if self._carry:
            if n < 2 * len(self._delim) + 4:  # tiny chunk: just join (a few bytes)
                chunk, self._carry = self._carry + chunk, b""
                n = len(chunk)
            else:
                pos = self._resume(chunk)
        while pos < n:
            state = self._state
            if state == _DATA:
                pos = self._data(chunk, pos)
            elif state == _HEADERS:
                pos = self._headers(chunk, pos)
            elif state == _PART_START:
                pos = self._part_start(chunk, pos)
            elif state == _PREAMBLE:
                pos = self._preamble(chunk, pos)
            elif state == _PADDING_WS:
                pos = _PADDING.match(chunk, pos).end()
                if pos < n:
                    if chunk[pos] != _CR:
                        raise MultipartError("no CRLF after the delimiter's padding")
                    self._state = _PADDING_LF
                    pos += 1
            elif state == _PADDING_LF:
                if chunk[pos] != _LF:
                    raise MultipartError("no CRLF after the delimiter's padding")
                self._next_part()
                pos += 1
            else:  # _END: the epilogue is ignored
                return

    def close(self) -> None:
        """The body has ended: :class:`MultipartError` unless its closing delimiter was read (the part
        that was open, if any, is not ended)."""
        self._carry = self._buf = b""
        self._hbuf = bytearray()
        if self._state != _END:
            raise MultipartError("the body ended before its closing boundary")

    # --- states ------------------------------------------------------------------------------------------
    def _preamble(self, chunk: bytes, pos: int) -> int:
        """Leading CR/LF, then exactly ``--boundary`` and CRLF, padding (spaces/tabs, then CRLF) or ``--``
        (an empty form); refused at the first byte that cannot belong there."""
        if not self._buf:
            pos = _LEADING_NEWLINES.match(chunk, pos).end()
            if pos == len(chunk):
                return pos
        first, old = self._first, len(self._buf)
        m, need = len(first), len(first) + 2
        buf = self._buf + chunk[pos:pos + need - old]
        if not first.startswith(buf[:m]):
            raise MultipartError("the body does not start with its boundary")
        after = buf[m:]
        if after[:1] in (b" ", b"\t"):  # padding: no part is open, so its CRLF only begins the first
            self._buf = b""
            self._state = _PADDING_WS
            return pos + m + 1 - old
        if after not in (b"", b"\r", b"-", b"\r\n", b"--"):
            raise MultipartError("no CRLF after the first boundary")
        if len(buf) < need:
            self._buf = buf
            return len(chunk)
        self._buf = b""
        self._state = _HEADERS if after == b"\r\n" else _END
        return pos + need - old

    def _headers(self, chunk: bytes, pos: int) -> int:
        """A part's header lines up to the blank line. The usual block lies in one chunk and is parsed
        from it; one that spans chunks is buffered (at most ``_HEADER_BLOCK_CAP`` bytes), its lines checked
        as they complete and the unfinished one as far as it goes."""
        if not self._hbuf:
            if chunk.startswith(b"\r\n", pos):
                return self._begin({}, pos + 2)
            k = chunk.find(b"\r\n\r\n", pos, pos + _HEADER_BLOCK_CAP + 2)
            if k >= 0:
                return self._begin(_header_lines(chunk[pos:k]), k + 4)
        buf = self._hbuf
        old = len(buf)
        buf += memoryview(chunk)[pos:pos + _HEADER_BLOCK_CAP + 2 - old]
        if buf.startswith(b"\r\n"):
            end, block = 2, b""
        else:
            k = buf.find(b"\r\n\r\n", max(0, old - 3))
            if k < 0:
                self._check_unfinished_headers()
                if len(buf) > _HEADER_BLOCK_CAP:  # (the checks refuse any such block first)
                    raise MultipartError("a part's headers are too large")
                return len(chunk)
            end, block = k + 4, bytes(buf[:k])
        self._hbuf = bytearray()
        self._hscan = self._hlines = 0
        return self._begin(_header_lines(block), pos + end - old)

    def _check_unfinished_headers(self) -> None:
        """Refuse a header block that spans chunks as soon as what arrived of it is wrong: its complete
        lines, their count, and the line under way (its length, a CR not before LF, an LF, its name)."""
        buf, scan = self._hbuf, self._hscan
        while True:
            k = buf.find(b"\r\n", scan)
            if k < 0:
                break
            _header_line(bytes(buf[scan:k]))
            self._hlines += 1
            if self._hlines > MAX_HEADER_LINES:
                raise MultipartError("a part has too many headers")
            scan = k + 2
        self._hscan = scan
        tail = bytes(buf[scan:])
        if not tail:
            return
        if tail[0] == _CR:  # the blank line ending the block, or nothing
            if len(tail) > 1:
                raise MultipartError("a part's header block has a CR without LF")
            return
        if self._hlines + 1 > MAX_HEADER_LINES:
            raise MultipartError("a part has too many headers")
        t = tail[:-1] if tail[-1] == _CR else tail  # a CR at the very end may be the line's CRLF
        name, colon, _ = t.partition(b":")
        if not colon:
            name = tail  # still the name: a CR in it is wrong already
        if name.translate(None, _TOKEN) or (colon and not name):
            raise MultipartError("a part's header line is not 'name: value'")
        if b"\r" in t:
            raise MultipartError("a part's header line has a CR without LF")
        if b"\n" in t:
            raise MultipartError("a part's header line has an LF without CR")
        if len(t) > MAX_HEADER_LINE:
            raise MultipartError("a part's header line is too long")

    def _begin(self, headers: dict[str, bytes], at: int) -> int:
        self._state = _PART_START
        self._open = True
        self._h.part_begin(headers)
        return at

    def _part_start(self, chunk: bytes, pos: int) -> int:
        """A part's first bytes. The CRLF that ended its headers may also begin the next delimiter, so data
        that starts with ``--boundary`` and then CRLF, ``--`` or padding is that delimiter (the part is
        empty); anything else is part data, from here. Only a start with ``-`` is looked at further: at
        most ``len(--boundary) + 2`` bytes, buffered in ``_buf`` while they span chunks."""
        old = self._buf
        if not old and chunk[pos] != _HYPHEN:  # the usual case: data
            self._state = _DATA
            return pos
        first, o = self._first, len(old)
        m = len(first)
        buf = old + chunk[pos:pos + m + 2 - o]
        k, follow = len(buf), None
        if first.startswith(buf[:m]):
            if k <= m or (k == m + 1 and buf[m] in (_CR, _HYPHEN)):  # not decided yet: the next chunk
                self._buf = buf
                return len(chunk)
            if k == m + 1:  # one byte follows, and it decides: padding or part data
                follow = _PADDING_WS if buf[m] in (_SPACE, _TAB) else None
            else:
                follow = self._after_delimiter(buf[m:])
        self._buf = b""
        if follow is not None:
            return self._enter(follow, pos + m - o)
        # part data: what was held from earlier chunks (a start of ``--boundary``, perhaps with the CR
        # after it, which no LF follows: no delimiter begins in it), then this chunk from ``pos``
        if old:
            self._h.part_data(memoryview(old))
        self._state = _DATA
        return pos

    def _data(self, chunk: bytes, pos: int) -> int:
        """Part data from ``pos``: up to the next delimiter (then the state after it), or to the end of the
        chunk less a tail that may start a delimiter (kept in ``_carry``)."""
        d, dl, n = self._delim, len(self._delim), len(chunk)
        start, search = pos, pos
        while True:
            j = chunk.find(d, search)
            if j < 0:
                k = chunk.rfind(b"\r", max(search, n - dl + 1))
                if k >= 0 and d.startswith(chunk[k:]):
                    self._emit(chunk, start, k)
                    self._carry = chunk[k:]
                else:
                    self._emit(chunk, start, n)
                return n
            a = j + dl
            if n - a >= 2:
                follow = self._after_delimiter(chunk[a:a + 2])
            elif n == a or chunk[a] in (_CR, _HYPHEN):  # what follows is not known yet: decide next chunk
                self._emit(chunk, start, j)
                self._carry = chunk[j:]
                return n
            else:  # one byte follows, and it decides: padding or part data
                follow = _PADDING_WS if chunk[a] in (_SPACE, _TAB) else None
            if follow is None:
                search = j + 1
                continue
            self._emit(chunk, start, j)
            return self._enter(follow, a)

    def _resume(self, chunk: bytes) -> int:
        """A chunk (at least ``2 * len(delimiter) + 4`` bytes) after one whose tail may have begun a
        delimiter: decide on ``_carry`` + this chunk's first bytes (no copy of the chunk). Returns where in
        ``chunk`` to go on."""
        carry, d = self._carry, self._delim
        self._carry = b""
        c, dl = len(carry), len(d)
        window = carry + chunk[:dl + 2]
        search = 0
        while True:
            j = window.find(d, search, c + dl - 1)  # a delimiter that starts in the carry
            if j < 0:
                break
            follow = self._after_delimiter(window[j + dl:j + dl + 2])
            if follow is not None:
                if j:
                    self._h.part_data(memoryview(carry)[:j])
                return self._enter(follow, j + dl) - c
            search = j + 1
        self._h.part_data(memoryview(carry))
        return 0

    @staticmethod
    def _after_delimiter(two: bytes) -> int | None:
        if two == b"\r\n":
            return _HEADERS
        if two == b"--":
            return _END
        if two[0] in (_SPACE, _TAB):
            return _PADDING_WS
        return None  # not a delimiter: part data

    def _enter(self, follow: int, at: int) -> int:
        """The current part ended with a delimiter; ``at`` indexes what follows it. Returns where to go on."""
        if follow == _PADDING_WS:  # ``at`` is a space or tab
            self._state = _PADDING_WS  # python-multipart ends the part once the padding's CRLF is read
            return at + 1
        self._open = False
        self._h.part_end()
        self._state = follow  # _HEADERS or _END
        return at + 2

    def _next_part(self) -> None:
        """The CRLF after a delimiter's padding: the part that was open ends (none is after the first
        delimiter), the next one's headers follow."""
        if self._open:
            self._open = False
            self._h.part_end()
        self._state = _HEADERS

    def _emit(self, chunk: bytes, a: int, b: int) -> None:
        if b > a:
            self._h.part_data(memoryview(chunk)[a:b])


def _header_line(line: bytes) -> tuple[str, bytes]:
    """One complete header line (its CRLF stripped) as (lower-cased name, value less leading spaces), with
    python-multipart's refusals: too long, a CR without LF, an LF without CR, a name that is not a token or
    is empty, no colon."""
    if len(line) > MAX_HEADER_LINE:
        raise MultipartError("a part's header line is too long")
    if b"\r" in line:
        raise MultipartError("a part's header line has a CR without LF")
    if b"\n" in line:
        raise MultipartError("a part's header line has an LF without CR")
    name, colon, value = line.partition(b":")
    if not colon or not name or name.translate(None, _TOKEN):
        raise MultipartError("a part's header line is not 'name: value'")
    return name.decode("latin-1").lower(), value.lstrip(b" ")


def _header_lines(block: bytes) -> dict[str, bytes]:
    """A part's header block (CRLF-separated lines, the blank line not included) as {name: value}; at most
    :data:`MAX_HEADER_LINES` lines. A later header of the same name replaces an earlier one."""
    headers: dict[str, bytes] = {}
    if not block:
        return headers
    lines = block.split(b"\r\n")
    if len(lines) > MAX_HEADER_LINES:
        raise MultipartError("a part has too many headers")
    for line in lines:
        name, value = _header_line(line)
        headers[name] = value
    return headers
