"""Streaming multipart uploads: each file part goes to disk chunk by chunk as it arrives, with byte caps
counted on the bytes actually received (413) and the type decided from the part's filename extension
(415) before any of its data is stored. The filename is used for nothing else: files on disk are named
by job id and type only. Validation of the content (``model.scan_io``) happens after the upload.

Cost per upload, kept small because every submit pays it: each chunk uvicorn hands over (~256 KB) is
written to an unbuffered file from a memoryview of the chunk (no copy of the upload in Python, not even
into a write buffer), and the file is
then checked in place (``model.scan_io.check_scan_file``: a memory map, numpy views, no parse into
float64), in the threadpool so the event loop keeps reading other uploads meanwhile.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request
from python_multipart.multipart import MultipartParser, parse_options_header

from jobstore.storage import SCAN_TYPES

from .errors import APIError

MAX_TEXT_FIELD_BYTES = 64 * 1024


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

    def discard(self) -> None:
        for f in self.files:
            f.tmp_path.unlink(missing_ok=True)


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


async def parse_multipart(request: Request, *, incoming: Path, file_fields: set[str], text_fields: set[str],
                          max_files: int, max_file_bytes: int, max_total_bytes: int) -> ParsedForm:
    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or not params.get(b"boundary"):
        raise APIError(415, "unsupported_media_type", "send the scan as multipart/form-data")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > max_total_bytes:
        # Refuse at once; the byte counting below is what enforces the cap for chunked bodies.
        raise APIError(413, "too_large", f"the request is {declared} bytes; the limit is {max_total_bytes}")

    incoming.mkdir(parents=True, exist_ok=True)
    form = ParsedForm()
    state: dict = {"headers": {}, "hname": b"", "hvalue": b"", "cur": None, "fh": None, "text": None}

    def on_part_begin():
        state["headers"] = {}
        state["cur"] = state["fh"] = state["text"] = None

    def on_header_field(data, start, end):
        state["hname"] += data[start:end]

    def on_header_value(data, start, end):
        state["hvalue"] += data[start:end]

    def on_header_end():
        state["headers"][state["hname"].decode("latin-1").lower()] = state["hvalue"]
        state["hname"] = state["hvalue"] = b""

    def on_headers_finished():
        _, disp = parse_options_header(state["headers"].get("content-disposition", b""))
        name = disp.get(b"name", b"").decode("utf-8", "replace")
        filename = disp.get(b"filename")
        if name in file_fields:
            if filename is None:
                raise APIError(400, "bad_request", f"field {name!r} must be a file")
            if len(form.files) >= max_files:
                raise APIError(413, "too_many_files", f"at most {max_files} files per request")
            fname = filename.decode("utf-8", "replace")
            ftype = file_type_from_name(fname)  # 415 before a byte of it is stored
            up = UploadedFile(name, ftype, incoming / f"{secrets.token_hex(16)}.part",
                              filename=display_name(fname))
            form.files.append(up)
            state["cur"] = up
            state["fh"] = open(up.tmp_path, "wb", buffering=0)  # raw: each chunk goes to the kernel as is
        elif name in text_fields and filename is None:
            state["text"] = name
            form.fields[name] = ""
        else:
            raise APIError(400, "bad_request", f"unexpected form field {name!r}")

    def on_part_data(data, start, end):
        n = end - start
        up = state["cur"]
        if up is not None:
            up.size += n
            if up.size > max_file_bytes:
                raise APIError(413, "too_large", f"{up.field} exceeds the limit of {max_file_bytes} bytes")
            _write_all(state["fh"], memoryview(data)[start:end])  # no copy of the chunk in Python
        elif state["text"] is not None:
            v = form.fields[state["text"]]
            if len(v) + n > MAX_TEXT_FIELD_BYTES:
                raise APIError(413, "too_large", f"field {state['text']!r} is too long")
            form.fields[state["text"]] = v + data[start:end].decode("utf-8", "replace")

    def on_part_end():
        if state["fh"] is not None:
            state["fh"].close()
            state["fh"] = None

    parser = MultipartParser(params[b"boundary"], callbacks={
        "on_part_begin": on_part_begin, "on_part_data": on_part_data, "on_part_end": on_part_end,
        "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_header_end": on_header_end, "on_headers_finished": on_headers_finished,
    })
    try:
        async for chunk in request.stream():
            form.received += len(chunk)
            if form.received > max_total_bytes:
                raise APIError(413, "too_large", f"the request exceeds the limit of {max_total_bytes} bytes")
            parser.write(chunk)
        parser.finalize()
    except APIError:
        _close(state)
        form.discard()
        raise
    except Exception as e:  # malformed multipart of any kind is the client's fault
        _close(state)
        form.discard()
        raise APIError(400, "bad_request", f"malformed multipart body: {e}") from None
    _close(state)
    return form


def _write_all(fh, view: memoryview) -> None:
    """A raw file's write may take fewer bytes than given (a signal, a full disk); finish the chunk."""
    while view:
        n = fh.write(view)
        if not n:
            raise OSError("the upload could not be written to storage")
        view = view[n:]


def _close(state: dict) -> None:
    if state.get("fh") is not None:
        state["fh"].close()
        state["fh"] = None


def parse_options(raw: str | None):
    """The ``options`` form field: a JSON object checked by the one options schema (422 otherwise)."""
    from .schemas import JobOptions

    if raw is None or not raw.strip():
        return JobOptions()
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as e:
        raise APIError(422, "bad_option", f"options is not JSON: {e}") from None
    return options_from_obj(data)


def options_from_obj(data):
    from pydantic import ValidationError

    from .schemas import JobOptions

    if data is None:
        return JobOptions()
    if not isinstance(data, dict):
        raise APIError(422, "bad_option", "options must be a JSON object")
    try:
        return JobOptions.model_validate(data)
    except ValidationError as e:
        msgs = []
        for err in e.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()))
            msgs.append(f"{loc}: {err.get('msg')}")
        raise APIError(422, "bad_option", "; ".join(msgs)) from None


def validate_scan(path: Path, file_type: str, settings) -> int:
    """Refuse at submit time whatever the engine's loader would refuse (a worker would choke on it):
    ``check_scan_file`` gives exactly ``load_scan``'s verdict and codes, checking a plain binary PLY in
    place and loading anything else fully. Returns the number of points. Sync: runs in the threadpool."""
    from model.errors import ScanError
    from model.scan_io import check_scan_file

    try:
        info = check_scan_file(path, file_type, max_bytes=settings.max_upload_bytes,
                               max_points=settings.max_points, min_points=settings.min_points)
    except ScanError as e:
        raise APIError(int(getattr(e, "status", 422) or 422), e.code, e.message) from None
    return info.num_points


def move_into(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(src, dst)
