"""Streaming multipart uploads: each file part goes to disk chunk by chunk as it arrives, with byte caps
counted on the bytes actually received (413) and the type decided from the part's filename extension
(415) before any of its data is stored. The filename is used for nothing else: files on disk are named
by job id and type only. Validation of the content (``model.scan_io``) happens after the upload.

Cost per upload, kept small because every submit pays it: the body is read from the ASGI ``receive``
and parsed by our own :class:`service.multipart.MultipartReader` (the delimiter found by ``bytes.find``
on each chunk), each piece of a file part written to an unbuffered file from a memoryview of the chunk
uvicorn handed over (no copy of the upload in Python, not even into a write buffer), and the file is
then checked in place (``model.scan_io.check_scan_file``: a memory map, numpy views, no parse into
float64), in the threadpool so the event loop keeps reading other uploads meanwhile.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request

from jobstore.storage import SCAN_TYPES

from .errors import APIError
from .multipart import MultipartReader, boundary_of, parse_options_header

MAX_TEXT_FIELD_BYTES = 64 * 1024
MAX_JSON_BODY_BYTES = 64 * 1024


@dataclass
class UploadedFile:
    field: str
    file_type: str
    tmp_path: Path
    size: int = 0
    filename: str | None = None


@dataclass
class ParsedForm:
    files: list[UploadedFile] = field(default_factory=list)
    fields: dict[str, str] = field(default_factory=dict)
    received: int = 0
    fingerprint: str | None = None  # sha256 of the request's path, fields and file bytes (idempotency)

    def discard(self) -> None:
        for f in self.files:
            f.tmp_path.unlink(missing_ok=True)


@dataclass
class ParsedJSON:
    """A JSON request body, read within its limit and parsed safely."""

    data: object
    fingerprint: str

    def discard(self) -> None:
        pass


def _check_declared_length(request: Request, limit: int) -> int | None:
    """The request's Content-Length when it is given; 413 at once when it is over ``limit``. A missing or
    lying Content-Length is caught by counting the bytes actually received."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit():
        if int(declared) > limit:
            raise APIError(413, "too_large", f"the request is {declared} bytes; the limit is {limit}")
        return int(declared)
    return None


def loads_json(raw: bytes, what: str, status: int = 400, code: str = "bad_json"):
    """Strict UTF-8 and JSON, with every way that can fail (bad bytes, syntax, nesting deep enough to
    exhaust the parser's recursion, an integer too long to convert) answered as ``status``/``code``."""
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise APIError(status, code, f"{what} is not valid UTF-8 (byte {e.start})") from None
    except RecursionError:
        raise APIError(status, code, f"{what} is nested too deeply") from None
    except json.JSONDecodeError as e:
        raise APIError(status, code, f"{what} is not JSON: {e.msg} (at character {e.pos})") from None
    except ValueError as e:  # e.g. an integer literal past Python's digit limit
        raise APIError(status, code, f"{what} is not acceptable JSON: {str(e)[:200]}") from None


async def read_json_body(request: Request, limit: int = MAX_JSON_BODY_BYTES) -> ParsedJSON:
    """The body, streamed and counted: 413 as soon as it passes ``limit`` (whatever Content-Length said),
    then parsed by :func:`loads_json` (400 ``bad_json`` for anything malformed)."""
    _check_declared_length(request, limit)
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > limit:
            raise APIError(413, "too_large", f"the JSON body exceeds the limit of {limit} bytes")
    raw = bytes(buf)
    fp = hashlib.sha256(request.url.path.encode() + b"\0" + raw).hexdigest()
    return ParsedJSON(loads_json(raw, "the request body") if raw.strip() else None, fp)


def check_free_disk(where: Path, need: int, keep_free: int) -> None:
    """507 when storing ``need`` more bytes would leave less than ``keep_free`` free under ``where``."""
    if keep_free <= 0:
        return
    free = shutil.disk_usage(where).free
    if free - need < keep_free:
        raise APIError(507, "insufficient_storage", "the service is short of disk space; retry later",
                       headers={"Retry-After": "60"})


def file_type_from_name(filename: str) -> str:
    """The engine's own mapping from a name to a type (415 for anything else)."""
    from model.errors import ScanError
    from model.scan_io import file_type_from_name as ft  # numpy/trimesh only: no torch

    try:
        t = ft(filename)
    except ScanError as e:
        raise APIError(int(e.status or 415), e.code, e.message) from None
    if t not in SCAN_TYPES:  # the engine knows a type storage does not: refuse it the same way
        raise APIError(415, "unsupported_type", f"unsupported file type {t!r}")
    return t


def display_name(filename: str | None) -> str | None:
    """The client's name, only for showing back: last path component, printable, bounded."""
    if not filename:
        return None
    name = filename.replace("\\", "/").rsplit("/", 1)[-1]
    return "".join(c for c in name if c.isprintable())[:200] or None


class _FormSink:
    """Where :class:`~service.multipart.MultipartReader` puts a form's parts: file parts straight into
    their files (from the reader's memoryviews: no copy in Python), text parts into bounded buffers, with
    the caps and refusals of the upload routes."""

    def __init__(self, form: ParsedForm, incoming: Path, file_fields: set[str], text_fields: set[str],
                 max_files: int, max_file_bytes: int, digest):
        self.form, self.incoming, self.digest = form, incoming, digest
        self.file_fields, self.text_fields = file_fields, text_fields
        self.max_files, self.max_file_bytes = max_files, max_file_bytes
        self.texts: dict[str, bytearray] = {}
        self.cur: UploadedFile | None = None
        self.fh = None
        self.text: bytearray | None = None
        self.text_name = ""

    def part_begin(self, headers: dict[str, bytes]) -> None:
        _, disp = parse_options_header(headers.get("content-disposition", b""))
        name = disp.get(b"name", b"").decode("utf-8", "replace")
        filename = disp.get(b"filename")
        if self.digest is not None:
            self.digest.update(b"\0part\0" + name.encode() + (b"\0file" if filename is not None else b"\0text"))
        if name in self.file_fields:
            if filename is None:
                raise APIError(400, "bad_request", f"field {name!r} must be a file")
            if len(self.form.files) >= self.max_files:
                raise APIError(413, "too_many_files", f"at most {self.max_files} files per request")
            fname = filename.decode("utf-8", "replace")
            ftype = file_type_from_name(fname)  # 415 before a byte of it is stored
            up = UploadedFile(name, ftype, self.incoming / f"{secrets.token_hex(16)}.part",
                              filename=display_name(fname))
            self.form.files.append(up)
            self.cur = up
            self.fh = open(up.tmp_path, "wb", buffering=0)  # raw: each chunk goes to the kernel as is
        elif name in self.text_fields and filename is None:
            self.text_name = name
            self.text = self.texts[name] = bytearray()
        else:
            raise APIError(400, "bad_request", f"unexpected form field {name!r}")

    def part_data(self, data: memoryview) -> None:
        up = self.cur
        if up is not None:
            up.size += len(data)
            if up.size > self.max_file_bytes:
                raise APIError(413, "too_large", f"{up.field} exceeds the limit of {self.max_file_bytes} bytes")
            _write_all(self.fh, data)
        elif self.text is not None:
            if len(self.text) + len(data) > MAX_TEXT_FIELD_BYTES:
                raise APIError(413, "too_large", f"field {self.text_name!r} is too long")
            self.text += data
        if self.digest is not None:
            self.digest.update(data)

    def part_end(self) -> None:
        self.close()
        self.cur = self.text = None

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None


async def parse_multipart(request: Request, *, incoming: Path, file_fields: set[str], text_fields: set[str],
                          max_files: int, max_file_bytes: int, max_total_bytes: int, keep_free_bytes: int = 0,
                          fingerprint: bool = False) -> ParsedForm:
    """Stream a multipart body to disk. ``keep_free_bytes``: refuse (507) an upload that would leave less
    disk free than that; ``fingerprint``: hash the path, fields and file bytes into ``form.fingerprint``.

    The body is read from the ASGI ``receive`` as it comes and counted: 413 once it passes
    ``max_total_bytes`` (whatever Content-Length said), before the chunk over the limit is parsed, and
    nothing more is read. Malformed multipart is 400, a body cut short before its closing boundary too."""
    boundary = boundary_of(request.headers.get("content-type", ""))
    if boundary is None:
        raise APIError(415, "unsupported_media_type", "send the scan as multipart/form-data")
    declared = _check_declared_length(request, max_total_bytes)

    incoming.mkdir(parents=True, exist_ok=True)
    check_free_disk(incoming, declared if declared is not None else max_file_bytes, keep_free_bytes)
    form = ParsedForm()
    digest = hashlib.sha256(request.url.path.encode()) if fingerprint else None
    sink = _FormSink(form, incoming, file_fields, text_fields, max_files, max_file_bytes, digest)
    receive = request.receive
    try:
        reader = MultipartReader(boundary, sink)
        while True:
            message = await receive()
            if message["type"] != "http.request":  # http.disconnect: the client went away mid-upload
                raise APIError(400, "bad_request", "the request body ended early (the client disconnected)")
            chunk = message.get("body", b"")
            if chunk:
                form.received += len(chunk)
                if form.received > max_total_bytes:
                    raise APIError(413, "too_large", f"the request exceeds the limit of {max_total_bytes} bytes")
                reader.feed(chunk)
            if not message.get("more_body", False):
                break
        reader.close()
    except APIError:
        sink.close()
        form.discard()
        raise
    except Exception as e:  # malformed multipart of any kind is the client's fault
        sink.close()
        form.discard()
        raise APIError(400, "bad_request", f"malformed multipart body: {str(e)[:300]}") from None
    sink.close()
    for name, raw in sink.texts.items():
        try:
            form.fields[name] = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            form.discard()
            raise APIError(400, "bad_request", f"field {name!r} is not valid UTF-8 (byte {e.start})") from None
    if digest is not None:
        form.fingerprint = digest.hexdigest()
    return form


def _write_all(fh, view: memoryview) -> None:
    """A raw file's write may take fewer bytes than given (a signal, a full disk); finish the chunk."""
    while view:
        n = fh.write(view)
        if not n:
            raise OSError("the upload could not be written to storage")
        view = view[n:]


def parse_options(raw: str | None):
    """The ``options`` form field: a JSON object checked by the one options schema (422 otherwise)."""
    if raw is None or not raw.strip():
        return options_from_obj(None)
    return options_from_obj(loads_json(raw.encode("utf-8"), "options", 422, "bad_option"))


def options_from_obj(data):
    """Options as parsed JSON -> ``JobOptions`` by ``model.options`` (the engine's own rules), 422 otherwise."""
    from model.errors import ScanError
    from model.options import parse_options as parse

    try:
        return parse(data)
    except ScanError as e:
        raise APIError(e.status, e.code, e.message) from None


def validate_scan(path: Path, file_type: str, settings) -> int:
    """Refuse at submit time whatever the engine's loader would refuse (a worker would choke on it):
    ``check_scan_file`` gives exactly ``load_scan``'s verdict and codes, checking a plain binary PLY in
    place and loading anything else fully. Returns the number of points. Sync: runs in the threadpool."""
    from model.errors import ScanError
    from model.scan_io import check_scan_file

    try:
        info = check_scan_file(path, file_type, **settings.scan_limits.caps())
    except ScanError as e:
        raise APIError(int(getattr(e, "status", 422) or 422), e.code, e.message) from None
    return info.num_points


def move_into(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(src, dst)
