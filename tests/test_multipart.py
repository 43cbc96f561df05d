"""``service.multipart.MultipartReader`` (the upload routes' multipart parser) against python-multipart's
``MultipartParser`` (the parser it replaced; the reader follows 0.0.37, the version the dependency is pinned
to), fed the same bodies in the same chunks; its refusals; and the upload route over it (413 / 400 / 415,
and not a byte read past the limit)."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import random
import sys
from pathlib import Path

import httpx
import pytest
from python_multipart.multipart import MultipartParser, MultipartState

from service.multipart import (MAX_HEADER_LINE, MAX_HEADER_LINES, MultipartError, MultipartReader,
                               boundary_of)

_SERVICE_TESTS = Path(__file__).resolve().parent / "service"
sys.path.insert(0, str(_SERVICE_TESTS))
from svc_helpers import blob_points, error_of, ply_bytes  # noqa: E402

# The service tests' fixtures (real Redis, the real app), loaded from their conftest rather than copied.
_spec = importlib.util.spec_from_file_location("_service_tests_conftest", _SERVICE_TESTS / "conftest.py")
_conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_conftest)
redis_url, env, make_client, client = _conftest.redis_url, _conftest.env, _conftest.make_client, _conftest.client


# --- the two parsers, recording the same events -----------------------------------------------------------
class _Events:
    """What a parser reported: ("begin", headers) once a part's headers are read, ("data", bytes) with
    consecutive pieces joined, ("end",) at its end."""

    def __init__(self):
        self.events: list = []

    def begin(self, headers: dict):
        self.events.append(("begin", dict(headers)))

    def data(self, b: bytes):
        if b:
            if self.events and self.events[-1][0] == "data":
                self.events[-1] = ("data", self.events[-1][1] + b)
            else:
                self.events.append(("data", bytes(b)))

    def end(self):
        self.events.append(("end",))

    def parts(self) -> list[tuple[dict, bytes]]:
        out, cur = [], None
        for ev in self.events:
            if ev[0] == "begin":
                cur = [ev[1], b""]
            elif ev[0] == "data":
                cur[1] += ev[1]
            else:
                out.append(tuple(cur))
                cur = None
        return out


class _Ours(_Events):
    def __init__(self, boundary: bytes):
        super().__init__()
        self.reader = MultipartReader(boundary, self)

    def part_begin(self, headers):
        self.begin(headers)

    def part_data(self, view: memoryview):
        assert isinstance(view, memoryview)
        self.data(bytes(view))

    def part_end(self):
        self.end()

    def feed(self, chunk: bytes):
        self.reader.feed(chunk)

    def close(self) -> bool:
        """True when the body was complete; False when close() refused it as unfinished."""
        try:
            self.reader.close()
        except MultipartError:
            return False
        return True


class _Theirs(_Events):
    def __init__(self, boundary: bytes):
        super().__init__()
        self._hdrs: dict = {}
        self._name = self._value = b""

        def part_begin():
            self._hdrs = {}

        def header_field(d, a, b):
            self._name += d[a:b]

        def header_value(d, a, b):
            self._value += d[a:b]

        def header_end():
            self._hdrs[self._name.decode("latin-1").lower()] = self._value
            self._name = self._value = b""

        self.parser = MultipartParser(boundary, callbacks={
            "on_part_begin": part_begin, "on_header_field": header_field, "on_header_value": header_value,
            "on_header_end": header_end, "on_headers_finished": lambda: self.begin(self._hdrs),
            "on_part_data": lambda d, a, b: self.data(d[a:b]), "on_part_end": self.end})

    def feed(self, chunk: bytes):
        self.parser.write(chunk)

    def close(self) -> bool:
        """True when the body was complete; False when it was not (``finalize`` refuses a body that never
        left the preamble; it lets any other unfinished body through, not in its END state)."""
        try:
            self.parser.finalize()
        except ValueError:
            return False
        return self.parser.state == MultipartState.END


def _run(parser, chunks: list[bytes]):
    """Feed ``chunks``; returns (index of the chunk that raised or None, complete-at-close or None)."""
    for i, c in enumerate(chunks):
        try:
            parser.feed(c)
        except (MultipartError, ValueError) as e:  # python-multipart's MultipartParseError is a ValueError
            assert isinstance(e, ValueError)
            return i, None
    return None, parser.close()


def _preamble_at(body: bytes) -> int | None:
    """Where the body's preamble (RFC 2046 5.1.1: anything but CR/LF before the first delimiter) begins, or
    None: the first byte after the leading CR/LF, when that is not the first delimiter's ``-``."""
    i = len(body) - len(body.lstrip(b"\r\n"))
    return i if i < len(body) and body[i] != ord("-") else None


def _same(body: bytes, boundary: bytes, chunks: list[bytes]) -> list[tuple[dict, bytes]] | None:
    """Both parsers on the same chunks: the same error at the same chunk, or the same events and the same
    verdict on whether the body was complete. Returns the parts of a complete body (else None).

    The one known deviation, a preamble: the reader refuses it at the chunk holding its first byte, with no
    event, where python-multipart goes into its PREAMBLE state at that byte (and then skips the preamble up
    to the first delimiter, or refuses the body in ``finalize`` when there is none)."""
    assert b"".join(chunks) == body
    ours, theirs = _Ours(boundary), _Theirs(boundary)
    got_ours, got_theirs = _run(ours, chunks), _run(theirs, chunks)
    sizes = [len(c) for c in chunks]
    pre = _preamble_at(body)
    if pre is not None:
        holding = next(i for i in range(len(chunks)) if sum(sizes[:i + 1]) > pre)
        assert got_ours == (holding, None) and ours.events == [], (got_ours, pre, sizes[:40])
        upto = _Theirs(boundary)
        upto.feed(body[:pre + 1])
        assert upto.parser.state == MultipartState.PREAMBLE and upto.events == []
        return None
    assert got_ours == got_theirs, (got_ours, got_theirs, sizes[:40])
    assert ours.events == theirs.events, sizes[:40]
    err, complete = got_ours
    return ours.parts() if err is None and complete else None


# --- bodies -------------------------------------------------------------------------------------------------
def _tricky_bytes(rng: random.Random, boundary: bytes, n: int) -> bytes:
    """Binary data full of near-delimiters: CRLF--, partial boundaries, the whole delimiter followed by
    anything but CRLF/--/padding, lone CRs and hyphens; never a real delimiter (counting the one that
    follows the data in a body)."""
    d = b"\r\n--" + boundary
    pieces = [b"\r\n--", b"\r\n-", b"\r", b"\n", b"--", b"-", d[:-1], d + b"x", d + b"\rx", d + b"-x",
              d[:len(d) // 2], b"\r\n\r\n", b"--" + boundary, d[2:] + b"\r\n", b"\r" + d]
    out = bytearray()
    while len(out) < n:
        if rng.random() < 0.3:
            out += rng.choice(pieces)
        else:
            out += rng.randbytes(rng.randint(1, 40))
    out = out[:n]
    j = out.find(d)
    while j >= 0:
        follow = bytes(out + d)[j + len(d):j + len(d) + 2]
        if follow in (b"\r\n", b"--") or follow[:1] in (b" ", b"\t"):
            out[j + 1] = ord("#")  # its CRLF is a CR# now: part data
        j = out.find(d, j + 1)
    assert len(out) == n
    return bytes(out)


def _httpx_body(files: dict, data: dict | None = None, boundary: bytes | None = None) -> tuple[bytes, bytes]:
    headers = {"content-type": "multipart/form-data; boundary=" + boundary.decode()} if boundary else None
    req = httpx.Request("POST", "http://t/v1/jobs", files=files, data=data, headers=headers)
    body = req.read()
    got = boundary_of(req.headers["content-type"])
    assert got and (boundary is None or got == boundary)
    return body, got


def _curl_body(boundary: bytes, parts: list[tuple[bytes, bytes]]) -> bytes:
    """What ``curl -F`` sends: its boundary style, Content-Disposition then Content-Type, a closing CRLF."""
    out = b""
    for disp, data in parts:
        out += b"--" + boundary + b"\r\n" + disp + b"\r\nContent-Type: application/octet-stream\r\n\r\n"
        out += data + b"\r\n"
    return out + b"--" + boundary + b"--\r\n"


def _hand_body(boundary: bytes, parts: list[tuple[list[bytes], bytes]], *, preamble=b"", padding=b"",
               first_padding=b"", closing=b"--", epilogue=b"") -> bytes:
    """A body made by hand: ``first_padding`` after the first delimiter and ``padding`` after each one
    between parts (transport padding), ``closing`` after the last one (``--``), then ``epilogue``."""
    out = preamble
    for i, (headers, data) in enumerate(parts):
        out += (b"--" + boundary + first_padding if i == 0 else b"\r\n--" + boundary + padding) + b"\r\n"
        out += b"".join(h + b"\r\n" for h in headers) + b"\r\n" + data
    if not parts:
        return preamble + b"--" + boundary + closing + epilogue
    return out + b"\r\n--" + boundary + closing + epilogue


# part data that begins like the next delimiter but is not one (the CRLF ending the headers and these bytes
# are no delimiter line), for the BOUNDARYxyz bodies
_NEAR_STARTS = [b"--BOUNDARYxyzX", b"--BOUNDARYxyz\rX", b"--BOUNDARYxyz-X", b"--BOUNDARYxyq\r\n",
                b"--BOUNDARYxyz\r\r", b"--BOUNDARYxyz-\r\n--BOUNDARYxy", b"-\r\n--BOUNDARYxyz-",
                b"--BOUNDARYxyz\r-\r\n--x"]

REFUSED = "refused"  # a body both parsers refuse (at the same chunk)
PREAMBLE = "preamble"  # a body with a preamble: the reader refuses it, python-multipart skips it (see _same)


def _bodies() -> list[tuple[str, bytes, bytes, list | None]]:
    """(name, body, boundary, the parts' data expected, or REFUSED)."""
    rng = random.Random(8)
    out = []
    for k in range(3):
        b = rng.randbytes(16).hex().encode()  # httpx's kind of boundary, known beforehand
        tricky = _tricky_bytes(rng, b, 1500 + 500 * k)  # this body's own boundary in the file's bytes
        body, b = _httpx_body({"scan": ("scan.ply", tricky)}, {"options": json.dumps({"units": "mm"})}, b)
        out.append((f"httpx_{k}", body, b, [json.dumps({"units": "mm"}).encode(), tricky]))
    body, b = _httpx_body({"a": ("a.ply", b"A" * 300), "b": ("b.xyz", b"0 0 0\n" * 50), "c": ("c", b"")})
    out.append(("httpx_three_files", body, b, [b"A" * 300, b"0 0 0\n" * 50, b""]))

    cb = b"------------------------" + b"d74496d66958873e"
    data = _tricky_bytes(rng, cb, 2000)
    body = _curl_body(cb, [(b'Content-Disposition: form-data; name="scan"; filename="scan.ply"', data),
                           (b'Content-Disposition: form-data; name="options"', b'{"up": "+z"}')])
    out.append(("curl", body, cb, [data, b'{"up": "+z"}']))

    hb = b"BOUNDARYxyz"
    h1 = [b'Content-Disposition: form-data; name="scan"; filename="a.ply"']
    d1, d2 = _tricky_bytes(rng, hb, 700), _tricky_bytes(rng, hb, 300)
    d3, d4 = _tricky_bytes(rng, b"-", 300), _tricky_bytes(rng, b"q" * 200, 1200)
    out += [
        ("padding", _hand_body(hb, [(h1, d1), (h1, d2)], padding=b" \t  "), hb, [d1, d2]),
        ("padding_tab", _hand_body(hb, [(h1, d2), (h1, d1), (h1, d2)], padding=b"\t"), hb, [d2, d1, d2]),
        ("preamble_and_epilogue", _hand_body(hb, [(h1, d1)], preamble=b"\r\n\r\n\n",
                                             epilogue=b"\r\nignored " + hb + b"\r\n--" + hb + b"\r\n"), hb, [d1]),
        ("long_epilogue", _hand_body(hb, [(h1, d2)], epilogue=b"\r\n" + d1), hb, [d2]),
        ("no_closing_crlf", _hand_body(hb, [(h1, d1)]), hb, [d1]),
        ("empty_form", _hand_body(hb, []), hb, []),
        ("empty_form_epilogue", _hand_body(hb, [], epilogue=b"\r\nanything"), hb, []),
        ("empty_part_no_headers", _hand_body(hb, [([], b""), ([], d2)]), hb, [b"", d2]),
        ("odd_headers", _hand_body(hb, [([b"Content-Disposition:form-data; name=x", b"X-A:   v ", b"x-a: w",
                                          b"Empty:", b"Tab: a\tb"], d2)]), hb, [d2]),
        ("eight_headers_at_the_limit", _hand_body(hb, [([b"H%d: " % i + b"v" * (MAX_HEADER_LINE - 4)
                                                        for i in range(MAX_HEADER_LINES)], d2)]), hb, [d2]),
        # the third part's "--BOUNDARYxyz\r\n" right after its headers is a delimiter (0.0.37): that part is
        # empty, and a fourth one, with no headers, is closed by the CRLF of its blank line and "--BOUNDARYxyz--"
        ("data_is_crlf_dashes", _hand_body(hb, [(h1, b"\r\n--"), (h1, b"\r\n--" + hb + b"-"),
                                              (h1, b"--" + hb + b"\r\n")]), hb,
         [b"\r\n--", b"\r\n--" + hb + b"-", b"", b""]),
        # a part with headers and no body: the CRLF ending its headers begins the next delimiter (0.0.37)
        ("empty_part_at_delimiter", b"--" + hb + b"\r\n" + h1[0] + b"\r\n\r\n--" + hb + b"\r\n" + h1[0]
         + b"\r\n\r\n" + d2 + b"\r\n--" + hb + b"--", hb, [b"", d2]),
        ("empty_part_at_closing", b"--" + hb + b"\r\n" + h1[0] + b"\r\n\r\n--" + hb + b"--\r\n", hb, [b""]),
        ("empty_parts_no_headers_at_delimiters", b"--" + hb + b"\r\n\r\n--" + hb + b"\r\n\r\n--" + hb + b"--",
         hb, [b"", b""]),
        ("empty_part_at_padded_delimiter", b"--" + hb + b"\r\n" + h1[0] + b"\r\n\r\n--" + hb + b" \t \r\n"
         + h1[0] + b"\r\n\r\n" + d1 + b"\r\n--" + hb + b"--", hb, [b"", d1]),
        ("data_starts_like_a_delimiter", _hand_body(hb, [(h1, p) for p in _NEAR_STARTS]), hb,
         list(_NEAR_STARTS)),
        ("data_starts_with_a_partial_delimiter", _hand_body(hb, [(h1, b"--" + hb[:4]), (h1, b"-"), (h1, b"--"),
                                                                 (h1, b"--" + hb + b"\r")]), hb,
         [b"--" + hb[:4], b"-", b"--", b"--" + hb + b"\r"]),
        ("one_byte_boundary_empty_parts", b"---\r\n\r\n---\r\nA: b\r\n\r\n----x\r\n-----", b"-",
         [b"", b"----x"]),
        # padding after the first delimiter (0.0.37), which ends no part
        ("first_boundary_padding", _hand_body(hb, [(h1, d1), (h1, d2)], first_padding=b" \t ", padding=b"\t"),
         hb, [d1, d2]),
        ("first_boundary_padding_no_headers", _hand_body(hb, [([], d2)], first_padding=b"\t"), hb, [d2]),
        # a preamble: the reader's one deviation on a whole body (it refuses; python-multipart skips it)
        ("preamble_text", b"This is the preamble.\r\n" + _hand_body(hb, [(h1, d2)]), hb, PREAMBLE),
        ("preamble_after_crlf", b"\r\n\nXYZ--" + hb + b"\r\n" + _hand_body(hb, [(h1, d2)]), hb, PREAMBLE),
        ("preamble_near_delimiters", b"x\r\n--" + hb + b"X\r\n--" + hb + b" \tx\r\n--" + hb + b"\rx\r\n"
         + _hand_body(hb, [(h1, d2)]), hb, PREAMBLE),
        ("preamble_no_boundary", b"just text, no boundary " + hb, hb, PREAMBLE),
        ("one_byte_boundary", _hand_body(b"-", [(h1, b"\r\n-\r\n--x-" + d3)]), b"-", [b"\r\n-\r\n--x-" + d3]),
        ("long_boundary", _hand_body(b"q" * 200, [(h1, d4)]), b"q" * 200, [d4]),
        # refused, at the same byte as python-multipart
        ("bad_first_boundary", b"--BOUNDARYxyq\r\n" + _hand_body(hb, [(h1, d2)])[15:], hb, REFUSED),
        ("first_boundary_then_junk", b"--" + hb + b"X\r\n\r\n\r\n--" + hb + b"--", hb, REFUSED),
        ("first_boundary_dash_junk", b"--" + hb + b"-X", hb, REFUSED),
        ("first_boundary_cr_junk", b"--" + hb + b"\rX", hb, REFUSED),
        ("padding_then_junk", _hand_body(hb, [(h1, d2), (h1, d2)], padding=b" x"), hb, REFUSED),
        ("padding_cr_junk", _hand_body(hb, [(h1, d2), (h1, d2)], padding=b" \r"), hb, REFUSED),
        ("nine_headers", _hand_body(hb, [([b"H%d: v" % i for i in range(9)], d2)]), hb, REFUSED),
        ("header_line_too_long", _hand_body(hb, [([b"H: " + b"v" * (MAX_HEADER_LINE - 2)], d2)]), hb, REFUSED),
        ("header_name_too_long", _hand_body(hb, [([b"H" * (MAX_HEADER_LINE + 5) + b": v"], d2)]), hb, REFUSED),
        ("header_no_colon", _hand_body(hb, [([b"Content-Disposition form-data"], d2)]), hb, REFUSED),
        ("header_bad_name", _hand_body(hb, [([b"Content Disposition: x"], d2)]), hb, REFUSED),
        ("header_empty_name", _hand_body(hb, [([b": x"], d2)]), hb, REFUSED),
        ("header_cr_in_value", _hand_body(hb, [([b"A: b\rc"], d2)]), hb, REFUSED),
        ("header_cr_in_name", _hand_body(hb, [([b"A\rb: c"], d2)]), hb, REFUSED),
        ("headers_cr_then_junk", b"--" + hb + b"\r\n\rX" + d2, hb, REFUSED),
        ("headers_endless", b"--" + hb + b"\r\nA: " + b"v" * 40000, hb, REFUSED),
        # a bare LF in a header line (0.0.37 refuses it in a value too)
        ("header_lf_in_value", _hand_body(hb, [([b"Lf: a\nb"], d2)]), hb, REFUSED),
        ("header_lf_ending_value", _hand_body(hb, [(h1 + [b"A: b\n"], d2)]), hb, REFUSED),
        ("header_lf_starting_value", _hand_body(hb, [([b"A:\nb", h1[0]], d2)]), hb, REFUSED),
        ("header_lf_after_spaces", _hand_body(hb, [([b"A:   \n"], d2)]), hb, REFUSED),
        ("header_lf_in_name", _hand_body(hb, [([b"A\nB: c"], d2)]), hb, REFUSED),
        ("header_lf_line", _hand_body(hb, [(h1 + [b"\nB: c"], d2)]), hb, REFUSED),
        ("headers_end_with_lf", b"--" + hb + b"\r\n" + h1[0] + b"\r\n\n" + d2 + b"\r\n--" + hb + b"--", hb,
         REFUSED),
        ("header_lf_in_long_value", _hand_body(hb, [([b"A: " + b"v" * 3000 + b"\n" + b"v" * 500], d2)]), hb,
         REFUSED),
        # padding after the first delimiter or an empty part's, then not CRLF
        ("first_boundary_padding_then_junk", b"--" + hb + b" \tx\r\n\r\n" + d2 + b"\r\n--" + hb + b"--", hb,
         REFUSED),
        ("first_boundary_padding_cr_junk", b"--" + hb + b" \r-\r\n\r\n" + d2 + b"\r\n--" + hb + b"--", hb,
         REFUSED),
        ("first_boundary_padding_dashes", b"--" + hb + b"\t--", hb, REFUSED),
        ("empty_part_padding_then_junk", b"--" + hb + b"\r\n" + h1[0] + b"\r\n\r\n--" + hb + b" x" + d2
         + b"\r\n--" + hb + b"--", hb, REFUSED),
        ("empty_part_padding_cr_junk", b"--" + hb + b"\r\n\r\n--" + hb + b"\t\rx\r\n--" + hb + b"--", hb,
         REFUSED),
    ]
    return out


BODIES = _bodies()


def _chunkings(body: bytes, boundary: bytes, rng: random.Random) -> list[list[bytes]]:
    """Whole; 1-byte chunks; random sizes from tiny to large; every delimiter cut at every offset, into two
    chunks and into three (a short middle chunk, for the join of a held-back tail with a small chunk)."""
    def cut(sizes):
        out, i = [], 0
        for s in sizes:
            out.append(body[i:i + s])
            i += s
        if i < len(body):
            out.append(body[i:])
        return [c for c in out if c]

    dl = len(boundary) + 4
    out = [[body], [body[i:i + 1] for i in range(len(body))]]
    for _ in range(6):
        out.append(cut([rng.choice([1, 2, 3, dl - 1, dl, dl + 1, dl + 2, 2 * dl + 3, 2 * dl + 4,
                                    rng.randint(1, 600)]) for _ in range(len(body))]))
    starts = [i for i in range(len(body)) if body.startswith(boundary, i)]
    if len(starts) > 12:  # the first and last few (the form's own delimiters, mostly) and a sample
        starts = starts[:3] + rng.sample(starts[3:-3], 6) + starts[-3:]
    for p in starts:
        for k in range(-4, dl + 4):
            q = p - 2 + k  # from 2 bytes before the delimiter (at p - 4) to 3 past the 2 bytes after it
            if 0 < q < len(body):
                out.append([body[:q], body[q:]])
                for m in (1, 2, dl - 1, dl + 2, 2 * dl + 3):
                    if q + m < len(body):
                        out.append([body[:q], body[q:q + m], body[q + m:]])
    return out


@pytest.mark.parametrize("name,body,boundary,expected", BODIES, ids=[b[0] for b in BODIES])
def test_reader_matches_python_multipart_on_every_chunking(name, body, boundary, expected):
    rng = random.Random(name)
    results = []
    for chunks in _chunkings(body, boundary, rng):
        results.append(_same(body, boundary, chunks))
    assert len(results) > 8
    if expected is PREAMBLE:  # python-multipart skips it: the rest it reads as the reader reads it alone
        theirs = _Theirs(boundary)
        got = _run(theirs, [body])
        first = body.find(b"\r\n--" + boundary + b"\r\n")
        if first < 0:
            assert got == (None, False)  # no boundary: finalize refuses it
        else:
            ours = _Ours(boundary)
            assert _run(ours, [body[first + 2:]]) == got == (None, True) and ours.events == theirs.events
    if expected is REFUSED or expected is PREAMBLE:
        assert all(r is None for r in results), name  # and _same checked both refused at the same chunk
        with pytest.raises(MultipartError, match="start with its boundary" if expected is PREAMBLE else ""):
            _feed_all(boundary, [body])
        return
    assert results[0] is not None and all(r == results[0] for r in results), name
    assert [data for _, data in results[0]] == expected
    for headers, _ in results[0]:
        assert all(k == k.lower() for k in headers)


def test_headers_come_out_as_sent():
    hb = b"b0undary"
    body = _hand_body(hb, [([b'Content-Disposition: form-data; name="scan"; filename="a b.ply"',
                             b"Content-Type:   application/x-ply ", b"X-Dup: 1", b"x-dup: 2"], b"payload")])
    ours = _Ours(hb)
    ours.feed(body)
    assert ours.close()
    assert ours.parts() == [({"content-disposition": b'form-data; name="scan"; filename="a b.ply"',
                              "content-type": b"application/x-ply ", "x-dup": b"2"}, b"payload")]


def test_truncated_bodies_end_as_python_multipart_did_and_are_refused_at_close():
    """Cut anywhere before the closing delimiter: the same events as python-multipart up to the cut (which
    ended there silently: its state is not END), and close() refuses the body; cut after it, the body is
    whole."""
    rng = random.Random(3)
    hb = b"BOUNDARYxyz"
    h1 = [b'Content-Disposition: form-data; name="scan"; filename="a.ply"']
    d1, d2 = _tricky_bytes(rng, hb, 300), _tricky_bytes(rng, hb, 200)
    body = _hand_body(hb, [(h1, d1), ([b'Content-Disposition: form-data; name="options"'], d2)],
                      padding=b"  ", preamble=b"\r\n", epilogue=b"\r\n")
    closing = body.rindex(b"\r\n--" + hb + b"--") + len(hb) + 6  # just past the closing "--"
    verdicts = []
    for cut in range(len(body) + 1):
        prefix = body[:cut]
        for size in (len(body), 7, 1):
            chunks = [prefix[i:i + size] for i in range(0, len(prefix), size)]
            verdicts.append((cut >= closing, _same(prefix, hb, chunks) is not None))
            if cut < closing:
                with pytest.raises(MultipartError, match="ended before"):
                    _feed_all(hb, chunks)
    assert all(whole == complete for whole, complete in verdicts)
    assert sum(not complete for _, complete in verdicts) == 3 * closing


def test_big_chunks_are_handed_on_as_views_without_copies():
    hb = b"zzBOUNDARYzz"
    data = bytes(range(256)) * 4096  # 1 MB
    body = _hand_body(hb, [([b'Content-Disposition: form-data; name="scan"; filename="a.ply"'], data)])
    head = body.index(b"\r\n\r\n") + 4
    chunks = [body[:head + 5000]] + [body[i:i + 262144] for i in range(head + 5000, len(body), 262144)]
    seen = []

    class H:
        def part_begin(self, headers):
            pass

        def part_data(self, view):
            seen.append(view)

        def part_end(self):
            pass

    r = MultipartReader(hb, H())
    for c in chunks:
        r.feed(c)
    r.close()
    assert b"".join(bytes(v) for v in seen) == data
    # each piece is a view into the chunk it came from, but for the few bytes held back over a cut
    copied = sum(v.nbytes for v in seen if not any(v.obj is c for c in chunks))
    assert copied <= len(chunks) * (len(hb) + 5)


# --- refusals -------------------------------------------------------------------------------------------------
def _feed_all(boundary: bytes, chunks: list[bytes]):
    r = MultipartReader(boundary, _Ours(boundary))
    for c in chunks:
        r.feed(c)
    r.close()


@pytest.mark.parametrize("body,match", [
    (b"garbage--b\r\n\r\nx\r\n--b--", "start with its boundary"),
    (b"\r\nXYZ--b\r\n\r\nx\r\n--b--", "start with its boundary"),  # a preamble: python-multipart skips it
    (b"XYZ\r\n--b\r\n\r\nx\r\n--b--", "start with its boundary"),  # the same
    (b"-b\r\n\r\nx\r\n--b--", "start with its boundary"),
    (b"--c\r\n\r\nx\r\n--b--", "start with its boundary"),
    (b"--bX\r\n", "no CRLF after the first boundary"),
    (b"--b\r\n" + b"H: " + b"v" * MAX_HEADER_LINE + b"\r\n\r\nx\r\n--b--", "too long"),
    (b"--b\r\n" + b"".join(b"H%d: v\r\n" % i for i in range(MAX_HEADER_LINES + 1)) + b"\r\nx\r\n--b--", "too many"),
    (b"--b\r\n" + b"A" * 100_000, "too long|too large"),
    (b"--b\r\nno colon here\r\n\r\nx\r\n--b--", "not 'name: value'"),
    (b"--b\r\nBad Name: v\r\n\r\nx\r\n--b--", "not 'name: value'"),
    (b"--b\r\n: v\r\n\r\nx\r\n--b--", "not 'name: value'"),
    (b"--b\r\nA: b\rc\r\n\r\nx\r\n--b--", "CR without LF"),
    (b"--b\r\nA: b\nc\r\n\r\nx\r\n--b--", "LF without CR"),
    (b"--b\r\nA: " + b"v" * 300 + b"\n\r\n\r\nx\r\n--b--", "LF without CR"),
    (b"--b \tx\r\n\r\nx\r\n--b--", "padding"),
    (b"--b\r\nA: v\r\n\r\n--b x", "padding"),
    (b"--b \t", "ended before"),
    (b"--b\r\nA: v\r\n\r\n--b", "ended before"),
    (b"--b\r\n\r\nx\r\n--b \tz", "padding"),
    (b"--b\r\n\r\nx\r\n--b", "ended before"),
    (b"--b\r\n\r\nx", "ended before"),
    (b"--b\r\nA: v", "ended before"),
    (b"", "ended before"),
    (b"\r\n\r\n", "ended before"),
])
def test_malformed_bodies_raise(body, match):
    for chunks in ([body], [body[i:i + 1] for i in range(len(body))], [body[:len(body) // 2], body[len(body) // 2:]]):
        with pytest.raises(MultipartError, match=match):
            _feed_all(b"b", [c for c in chunks if c])


def test_oversized_headers_are_refused_without_buffering_them():
    """A header block that never ends is refused within the first header line's limit, fed at once or
    byte by byte, and never more than the largest valid block is held."""
    r = MultipartReader(b"b", _Ours(b"b"))
    r.feed(b"--b\r\nA: ")
    fed = 0
    with pytest.raises(MultipartError, match="too long"):
        while fed < 1_000_000:
            r.feed(b"v" * 64)
            fed += 64
    assert fed <= MAX_HEADER_LINE
    assert len(r._hbuf) <= MAX_HEADER_LINE + 64
    with pytest.raises(MultipartError):
        MultipartReader(b"b", _Ours(b"b")).feed(b"--b\r\n" + b"H: v\r\n" * 20_000)


@pytest.mark.parametrize("boundary", [b"", b"a\rb", b"a\nb", b"x" * 257])
def test_bad_boundaries_are_refused(boundary):
    with pytest.raises(MultipartError):
        MultipartReader(boundary, _Ours(b"b"))


def test_boundary_of():
    assert boundary_of('multipart/form-data; boundary="a b;c"') == b"a b;c"
    assert boundary_of("Multipart/Form-Data; boundary=xyz") == b"xyz"
    assert boundary_of("multipart/form-data") is None
    assert boundary_of("multipart/form-data; boundary=") is None
    assert boundary_of("multipart/mixed; boundary=xyz") is None
    assert boundary_of("application/json") is None
    assert boundary_of("") is None


# --- through the API ------------------------------------------------------------------------------------------
PLY = ply_bytes(blob_points(3000))
_DISP = b'Content-Disposition: form-data; name="scan"; filename="scan.ply"'


class _CountingApp:
    """The app, counting what its ASGI ``receive`` handed out (bytes and http.request messages)."""

    def __init__(self, app):
        self.app, self.bytes, self.messages = app, 0, 0

    async def __call__(self, scope, receive, send):
        async def counted():
            message = await receive()
            if message["type"] == "http.request":
                self.messages += 1
                self.bytes += len(message.get("body", b""))
            return message
        await self.app(scope, counted if scope["type"] == "http" else receive, send)


def _post_streamed(env, chunks, *, content_type: str, **settings):
    """POST /v1/jobs with the body streamed chunk by chunk into the app (httpx's ASGI transport hands each
    chunk to ``receive`` as it comes). Returns (response, counting app, chunks the client produced)."""
    from service.main import create_app

    app = _CountingApp(create_app(env.settings(**settings)))
    produced = []

    async def body():
        for c in chunks:
            produced.append(len(c))
            yield c

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://testserver") as c:
            return await c.post("/v1/jobs", content=body(), headers={"content-type": content_type})
    return asyncio.run(go()), app, produced


def test_a_streamed_upload_is_accepted(env):
    b = b"streamedBOUNDARY"
    body = _hand_body(b, [([_DISP], PLY)])
    chunks = [body[i:i + 1000] for i in range(0, len(body), 1000)]
    r, app, _ = _post_streamed(env, chunks, content_type="multipart/form-data; boundary=streamedBOUNDARY")
    assert r.status_code == 202, r.text
    assert app.bytes == len(body)
    stored = env.data_dir / "jobs" / r.json()["id"] / "scan.ply"
    assert stored.read_bytes() == PLY


def test_a_file_over_the_cap_is_413_and_nothing_past_the_limit_is_read(env):
    b = b"capBOUNDARY"
    head = b"--" + b + b"\r\n" + _DISP + b"\r\n\r\n"
    chunks = [head] + [b"\0" * 4096] * 500  # a 2 MB file, endlessly more than the 20 kB cap
    r, app, produced = _post_streamed(env, chunks, content_type="multipart/form-data; boundary=capBOUNDARY",
                                      max_upload_bytes=20_000)
    assert r.status_code == 413 and error_of(r)["code"] == "too_large"
    assert "exceeds the limit of 20000 bytes" in error_of(r)["message"]
    # the chunk that passed the cap was the last one taken
    assert app.bytes <= len(head) + 20_000 + 4096 and app.messages == 1 + 20_000 // 4096 + 1
    assert len(produced) < len(chunks)
    assert not list((env.data_dir / "incoming").glob("*.part"))


def test_a_body_over_the_request_cap_is_413_before_the_chunk_is_parsed(env):
    """The request's own cap (files + 1 MB), counted on what receive handed out: here 1 MB of leading
    CRLFs, which no part's cap counts."""
    b = b"capBOUNDARY"
    crlf = b"\r\n" * 32768  # 64 kB
    chunks = [crlf] * 40 + [b"--" + b + b"\r\n" + _DISP + b"\r\n\r\n" + PLY + b"\r\n--" + b + b"--"]
    r, app, produced = _post_streamed(env, chunks, content_type="multipart/form-data; boundary=capBOUNDARY",
                                      max_upload_bytes=20_000)
    limit = 20_000 + 1_000_000
    assert r.status_code == 413 and error_of(r)["code"] == "too_large"
    assert f"the request exceeds the limit of {limit} bytes" in error_of(r)["message"]
    assert limit < app.bytes <= limit + len(crlf) and app.messages == limit // len(crlf) + 1
    assert len(produced) < len(chunks)


def test_a_declared_length_over_the_cap_is_413_before_a_byte_is_read(make_client, env):
    client = make_client(max_upload_bytes=20_000)
    r = client.post("/v1/jobs", files={"scan": ("scan.ply", b"\0" * 1_100_000)})
    assert r.status_code == 413 and error_of(r)["code"] == "too_large"
    assert "the limit is 1020000" in error_of(r)["message"]


@pytest.mark.parametrize("body", [
    b"--b\r\ngarbage",
    b"garbage",
    b"--b\r\n" + _DISP + b"\r\n\r\n" + PLY,  # no closing boundary: the upload was cut short
    b"--b\r\nBad Header\r\n\r\n" + PLY + b"\r\n--b--",
    b"--b\r\n" + _DISP + b"\nX-Bare-Lf: v\r\n\r\n" + PLY + b"\r\n--b--",  # a bare LF in a header line
    b"--b\r\n" + b"".join(b"H%d: v\r\n" % i for i in range(9)) + b"\r\n" + PLY + b"\r\n--b--",
    b"--b\r\n" + _DISP + b"\r\n\r\n" + PLY + b"\r\n--b  junk\r\n",
    b"",
])
def test_malformed_multipart_is_400(client, env, body):
    r = client.post("/v1/jobs", content=body, headers={"content-type": "multipart/form-data; boundary=b"})
    assert r.status_code == 400, r.text
    assert error_of(r)["code"] == "bad_request"
    assert not list((env.data_dir / "incoming").glob("*.part"))


def test_a_well_formed_hand_made_body_is_202(client, env):
    body = _hand_body(b"b", [([_DISP], PLY), ([b'Content-Disposition: form-data; name="options"'], b'{"units": "mm"}')],
                      preamble=b"\r\n", padding=b" \t", epilogue=b"\r\nepilogue")
    r = client.post("/v1/jobs", content=body, headers={"content-type": 'multipart/form-data; boundary="b"'})
    assert r.status_code == 202, r.text
    assert r.json()["options"] == {"units": "mm"}
    assert (env.data_dir / "jobs" / r.json()["id"] / "scan.ply").read_bytes() == PLY


@pytest.mark.parametrize("ctype", ["application/json", "multipart/form-data", "multipart/mixed; boundary=b",
                                   "text/plain; boundary=b", None])
def test_not_multipart_form_data_is_415(client, ctype):
    body = _hand_body(b"b", [([_DISP], PLY)])
    headers = {"content-type": ctype} if ctype else {}
    r = client.post("/v1/jobs", content=body, headers=headers)
    assert r.status_code == 415 and error_of(r)["code"] == "unsupported_media_type"


def test_a_boundary_over_256_bytes_is_400(client, env):
    b = b"q" * 257
    body = _hand_body(b, [([_DISP], PLY)])
    r = client.post("/v1/jobs", content=body, headers={"content-type": "multipart/form-data; boundary=" + b.decode()})
    assert r.status_code == 400 and error_of(r)["code"] == "bad_request"
    assert "bad boundary" in error_of(r)["message"]
