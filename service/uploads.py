"""Streaming ``multipart/form-data`` reader for ``POST /animate``: file parts go straight to storage.

Starlette's form parser spools every file part to a temporary file with no size cap; this reader
instead feeds the request stream to python-multipart's push parser and writes ``mesh`` and
``video`` into the upload directory as they arrive, counting bytes against per-file caps (413 at
the first byte over) and hashing them (the idempotency fingerprint). Text fields are bounded too,
and so is the number of parts. File names and part content types sent by the client are ignored:
formats are sniffed from the bytes later.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from service.problems import ProblemError

FILE_FIELDS = ("mesh", "video")
MAX_PARTS = 32
SNIFF_BYTES = 64


@dataclass
class ReceivedFile:
    """One stored file part."""

    path: Path
    bytes: int = 0
    head: bytes = b""
    sha256: str = ""


@dataclass
class ReceivedForm:
    """What the multipart body held."""

    files: dict[str, ReceivedFile] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)


class _Part:
    def __init__(self) -> None:
        self.headers: dict[bytes, bytes] = {}
        self.name: str | None = None
        self.is_file = False
        self.sink: Any = None
        self.hasher: Any = None
        self.file: ReceivedFile | None = None
        self.text = bytearray()


class _Collector:
    """python-multipart callbacks → files on disk and bounded text fields."""

    def __init__(self, directory: Path, caps: dict[str, int], max_field_bytes: int) -> None:
        self.directory = directory
        self.caps = caps
        self.max_field_bytes = max_field_bytes
        self.form = ReceivedForm()
        self.part: _Part | None = None
        self.header_field = bytearray()
        self.header_value = bytearray()
        self.parts = 0
        self.error: ProblemError | None = None

    # header callbacks
    def on_part_begin(self) -> None:
        self.parts += 1
        if self.parts > MAX_PARTS:
            raise ProblemError("invalid_parameters", "too_many_parts", f"at most {MAX_PARTS} form parts")
        self.part = _Part()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self.header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self.header_value += data[start:end]

    def on_header_end(self) -> None:
        assert self.part is not None
        self.part.headers[bytes(self.header_field).lower()] = bytes(self.header_value)
        self.header_field.clear()
        self.header_value.clear()

    def on_headers_finished(self) -> None:
        part = self.part
        assert part is not None
        disposition, options = parse_options_header(part.headers.get(b"content-disposition", b""))
        if disposition != b"form-data" or b"name" not in options:
            raise ProblemError(
                "invalid_parameters", "bad_multipart", "every part needs Content-Disposition: form-data"
            )
        name = options[b"name"].decode("utf-8", "replace")
        if name in self.form.files or name in self.form.fields:
            raise ProblemError("invalid_parameters", "duplicate_field", f"form field {name!r} given twice")
        part.name = name
        if name in FILE_FIELDS:
            part.is_file = True
            path = self.directory / f"{name}.upload"
            part.file = ReceivedFile(path)
            part.sink = open(path, "wb")  # noqa: SIM115 - closed in on_part_end / close()
            part.hasher = hashlib.sha256()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        part = self.part
        assert part is not None and part.name is not None
        chunk = data[start:end]
        if part.is_file:
            f = part.file
            assert f is not None
            f.bytes += len(chunk)
            if f.bytes > self.caps[part.name]:
                raise ProblemError(
                    "payload_too_large",
                    f"{part.name}_too_large",
                    f"the {part.name} file is larger than {self.caps[part.name]} bytes",
                    limit_bytes=self.caps[part.name],
                )
            if len(f.head) < SNIFF_BYTES:
                f.head += chunk[: SNIFF_BYTES - len(f.head)]
            part.hasher.update(chunk)
            part.sink.write(chunk)
        else:
            part.text += chunk
            if len(part.text) > self.max_field_bytes:
                raise ProblemError(
                    "payload_too_large",
                    "field_too_large",
                    f"form field {part.name!r} is larger than {self.max_field_bytes} bytes",
                )

    def on_part_end(self) -> None:
        part = self.part
        assert part is not None and part.name is not None
        if part.is_file:
            part.sink.close()
            assert part.file is not None
            part.file.sha256 = part.hasher.hexdigest()
            self.form.files[part.name] = part.file
        else:
            try:
                self.form.fields[part.name] = part.text.decode("utf-8")
            except UnicodeDecodeError:
                raise ProblemError(
                    "invalid_parameters", "bad_multipart", f"form field {part.name!r} is not UTF-8"
                ) from None
        self.part = None

    def close(self) -> None:
        if self.part is not None and self.part.sink is not None:
            self.part.sink.close()

    def callbacks(self) -> dict[str, Any]:
        return {
            "on_part_begin": self.on_part_begin,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
        }


async def read_form(
    request: Request, directory: Path, *, caps: dict[str, int], max_field_bytes: int, max_total_bytes: int
) -> ReceivedForm:
    """Stream the multipart body into ``directory``; raise :class:`ProblemError` on any violation."""
    ctype, options = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        raise ProblemError(
            "unsupported_media_type",
            "not_multipart",
            "POST /animate takes multipart/form-data with parts mesh, video and optional params",
        )
    boundary = options.get(b"boundary")
    if not boundary or len(boundary) > 200:
        raise ProblemError("invalid_parameters", "bad_multipart", "multipart boundary missing or too long")
    collector = _Collector(directory, caps, max_field_bytes)
    parser = MultipartParser(boundary, collector.callbacks(), max_size=max_total_bytes)
    total = 0
    try:
        async for chunk in request.stream():
            total += len(chunk)
            if total > max_total_bytes:
                raise ProblemError(
                    "payload_too_large",
                    "request_too_large",
                    f"the request body is larger than {max_total_bytes} bytes",
                )
            if chunk:
                parser.write(chunk)
        parser.finalize()
    except MultipartParseError as exc:
        raise ProblemError(
            "invalid_parameters", "bad_multipart", f"malformed multipart body: {exc}"
        ) from None
    except ClientDisconnect:
        raise ProblemError("bad_request", "client_disconnected", "the client went away mid-upload") from None
    finally:
        collector.close()
    if collector.part is not None:
        raise ProblemError("invalid_parameters", "bad_multipart", "the multipart body ends inside a part")
    for name in FILE_FIELDS:
        if name not in collector.form.files:
            raise ProblemError("invalid_parameters", "missing_file", f"the form has no {name!r} file part")
    return collector.form
