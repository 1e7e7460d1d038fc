"""The record format both stores write: one self-checking byte string per basis version.

Layout (all integers little-endian)::

    offset  size  content
    0       8     magic b"LERBASIS"
    8       4     format version (uint32), FORMAT_VERSION
    12      4     header length H (uint32), in bytes
    16      4     CRC-32 of the header bytes (uint32)
    20      4     reserved, zero
    24      H     header: UTF-8 JSON (see below)
    ...           zero padding up to the next multiple of 64
    P       ...   payload: the arrays' raw bytes, each starting on a multiple of 64

The header holds the :class:`~precoder.store.base.VersionInfo` fields
(``ler_id``, ``version``, ``created_at``, ``fingerprint``, ``rank``,
``n_elements``, ``n_samples``, ``metadata``), the basis' scalars
(``method``, ``sigma_rel_threshold``, ``residual``, ``power_scale``,
``spread_wl``, ``n_columns``) and its radio model (``radio``: element
pattern, propagation, band), the payload's length and
SHA-256, and one entry per array: ``name``, ``dtype`` (numpy string, always
little-endian: ``<f8``, ``<c16``), ``shape``, ``order`` (``C`` or ``F``),
``offset`` (from the payload start) and ``nbytes``. The record's length must be
exactly ``P + payload_bytes``.

Format 2 stores positions as ``(N, 3)`` and ``(Q, 3)`` and ``S`` as ``r x M``
(``M = F Q`` with a band). Format 1 records (2-D positions, written before
3-D existed) are still read, their positions taken at ``z = 0``: they decode
to the same basis, with the same fingerprint.

:func:`decode` checks all of it (magic, format version, header CRC, JSON,
expected arrays with the expected dtypes and mutually consistent shapes,
length, payload SHA-256) and raises :class:`~precoder.store.base.CorruptRecord`
naming the first failed check, so a damaged record is never served.
:func:`decode_info` checks only the prefix and the header (cheap listings).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.points import DIM
from nearfield.radio import Radio
from precoder.store.base import CorruptRecord, VersionInfo

MAGIC = b"LERBASIS"
FORMAT_VERSION = 2
ALIGNMENT = 64
_PREFIX = struct.Struct("<8sIII4x")
PREFIX_BYTES = _PREFIX.size
"""Bytes before the header; ``PREFIX_BYTES + header length`` bytes give the header."""


@dataclass(frozen=True)
class _ArraySpec:
    """An array of the format: its name, dtype, memory order and symbolic shape."""

    name: str
    dtype: str
    order: str
    shape: tuple[str, ...]  # symbols: N, Q, r, m, or a literal integer as text


_ARRAYS: tuple[_ArraySpec, ...] = (
    _ArraySpec("elements_wl", "<f8", "C", ("N", str(DIM))),
    _ArraySpec("points_wl", "<f8", "C", ("Q", str(DIM))),
    _ArraySpec("singular_values", "<f8", "C", ("m",)),
    _ArraySpec("B", "<c16", "F", ("N", "r")),
    _ArraySpec("S", "<c16", "C", ("r", "M")),
)
#: Format 1 (before 3-D and bands): positions (N, 2) and (Q, 2), S (r, Q). Still read.
_ARRAYS_V1: tuple[_ArraySpec, ...] = (
    _ArraySpec("elements_wl", "<f8", "C", ("N", "2")),
    _ArraySpec("points_wl", "<f8", "C", ("Q", "2")),
    *_ARRAYS[2:4],
    _ArraySpec("S", "<c16", "C", ("r", "Q")),
)
_READABLE_FORMATS = {1: _ARRAYS_V1, FORMAT_VERSION: _ARRAYS}


def _align(n: int) -> int:
    return -(-n // ALIGNMENT) * ALIGNMENT


def _info_fields(info: VersionInfo) -> dict[str, Any]:
    """Return the fields of ``info`` as a JSON-friendly dict (the inverse of ``_info_of``)."""
    return {
        "ler_id": info.ler_id,
        "version": info.version,
        "created_at": info.created_at,
        "fingerprint": info.fingerprint,
        "rank": info.rank,
        "n_elements": info.n_elements,
        "n_samples": info.n_samples,
        "metadata": dict(info.metadata),
    }


def _header_for(
    info: VersionInfo, basis: LerBasis
) -> tuple[dict[str, Any], list[np.ndarray | None]]:
    """Return the header (without payload checksum) and the arrays, in payload order.

    ``S`` is None there: :func:`_rows_into` writes it from the basis' blocks.
    """
    arrays: list[np.ndarray | None] = []
    entries: list[dict[str, Any]] = []
    offset = 0
    for spec in _ARRAYS:
        if spec.name == "S":
            # Written from the basis' padded blocks by encode_streamed: the (r, M) array
            # (0.73 GB for a band over the paper's LER) is never made.
            arr = None
            shape = [basis.rank, basis.n_columns]
            nbytes = basis.rank * basis.n_columns * np.dtype(spec.dtype).itemsize
        else:
            value = np.asarray(getattr(basis, spec.name))
            arr = (
                np.asfortranarray(value, dtype=spec.dtype)
                if spec.order == "F"
                else np.ascontiguousarray(value, dtype=spec.dtype)
            )
            shape, nbytes = list(arr.shape), arr.nbytes
        entries.append(
            {
                "name": spec.name,
                "dtype": spec.dtype,
                "order": spec.order,
                "shape": shape,
                "offset": offset,
                "nbytes": nbytes,
            }
        )
        arrays.append(arr)
        offset = _align(offset + nbytes)
    header = {
        "format": "ler-basis",
        "format_version": FORMAT_VERSION,
        **_info_fields(info),
        "method": basis.method,
        "sigma_rel_threshold": basis.sigma_rel_threshold,
        "residual": basis.residual,
        "radio": basis.radio.as_dict(),
        "power_scale": basis.power_scale,
        "spread_wl": basis.spread_wl,
        "n_columns": basis.n_columns,
        "arrays": entries,
        "payload_bytes": offset,
    }
    return header, arrays


def encode(info: VersionInfo, basis: LerBasis) -> bytes:
    """Return the record of ``basis`` stored as version ``info``, as bytes.

    The same bytes as :func:`encode_streamed`'s head and payload pieces, one after another.
    """
    record = encode_streamed(info, basis)
    return bytes(next(record.chunks(record.total_bytes)))


#: The reused buffer ``S``'s rows are gathered into from the basis' blocks, bytes.
_ROWS_BUFFER_BYTES = 32 * 2**20


@dataclass(frozen=True, eq=False)
class StreamedRecord:
    """A record as pieces written one after the other, without the whole payload in memory.

    ``pieces()`` yields the head (prefix, header with the payload's checksum) and then
    the payload; a piece may be a view of a buffer the next one reuses, so each must be
    written (or copied) before the next is asked for. ``total_bytes`` is their sum.
    """

    head: bytes
    total_bytes: int
    payload: Callable[[], Iterator[memoryview]]

    def pieces(self) -> Iterator[memoryview]:
        """Yield the record's bytes in order (see the class' note on reuse)."""
        yield memoryview(self.head)
        yield from self.payload()

    def chunks(self, size: int) -> Iterator[memoryview]:
        """Yield the record's bytes in chunks of ``size`` (the last one shorter), in order.

        Each chunk is a view of one reused buffer: use it before asking for the next.
        """
        buffer = memoryview(bytearray(min(size, self.total_bytes)))
        filled = 0
        for piece in self.pieces():
            while piece:
                n = min(len(piece), len(buffer) - filled)
                buffer[filled : filled + n] = piece[:n]
                filled += n
                piece = piece[n:]
                if filled == len(buffer):
                    yield buffer
                    filled = 0
        if filled:
            yield buffer[:filled]


def encode_streamed(info: VersionInfo, basis: LerBasis) -> StreamedRecord:
    """Return the record of ``basis`` stored as version ``info``, as pieces.

    The payload is read twice, once for its checksum and once to write it; ``S``
    (``r x M``: 0.73 GB for a band over the paper's LER) is gathered from the basis'
    padded blocks a few rows at a time into one reused buffer of 32 MiB, so a record
    never costs its size in memory again.

    Parameters
    ----------
    info : VersionInfo
        The version's identity and metadata (must be JSON-serialisable).
    basis : LerBasis
        The basis; its arrays are written raw, little-endian, bit for bit.
    """
    if (info.rank, info.n_elements, info.n_samples) != (
        basis.rank,
        basis.n_elements,
        basis.n_samples,
    ):
        raise ValueError(
            f"VersionInfo says r={info.rank}, N={info.n_elements}, Q={info.n_samples} but the "
            f"basis has r={basis.rank}, N={basis.n_elements}, Q={basis.n_samples}"
        )
    header, arrays = _header_for(info, basis)
    payload_bytes = header["payload_bytes"]
    row_bytes = basis.n_columns * 16
    rows_per_piece = max(1, _ROWS_BUFFER_BYTES // max(row_bytes, 1))
    buffer = np.empty(min(rows_per_piece, max(basis.rank, 1)) * row_bytes, dtype=np.uint8)
    ends = [entry["offset"] for entry in header["arrays"][1:]] + [payload_bytes]

    def payload() -> Iterator[memoryview]:
        for entry, arr, end in zip(header["arrays"], arrays, ends, strict=True):
            if arr is None:
                for first in range(0, basis.rank, rows_per_piece):
                    last = min(first + rows_per_piece, basis.rank)
                    piece = buffer[: (last - first) * row_bytes]
                    _rows_into(piece, basis, first, last)
                    yield memoryview(piece)
            else:
                # ravel(order="K") is a view in memory order, C or F: the raw bytes as they are.
                yield memoryview(arr.ravel(order="K").view(np.uint8))
            padding = end - entry["offset"] - entry["nbytes"]
            if padding:
                yield memoryview(bytes(padding))

    digest = hashlib.sha256()
    for piece in payload():
        digest.update(piece)
    header["payload_sha256"] = digest.hexdigest()
    try:
        header_bytes = json.dumps(header, allow_nan=False, separators=(",", ":")).encode()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"record metadata must be finite JSON values: {exc}") from None
    prefix = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(header_bytes), zlib.crc32(header_bytes))
    head = prefix + header_bytes
    head += bytes(_align(len(head)) - len(head))
    return StreamedRecord(head, len(head) + payload_bytes, payload)


def _rows_into(region: NDArray[np.uint8], basis: LerBasis, first: int, last: int) -> None:
    """Write rows ``first:last`` of ``S`` (C order, little-endian complex128) into ``region``."""
    rows = region.view("<c16").reshape(last - first, basis.n_columns)
    blocks = basis.S_blocks
    width = blocks.shape[2]
    for index in range(blocks.shape[0]):
        lo = index * width
        hi = min(lo + width, basis.n_columns)
        if hi > lo:
            rows[:, lo:hi] = blocks[index, first:last, : hi - lo]


def _parse_header(prefix_and_header: bytes | memoryview, where: str) -> dict[str, Any]:
    """Return the checked header of a record whose first bytes are given."""
    data = memoryview(prefix_and_header)
    if len(data) < PREFIX_BYTES:
        raise CorruptRecord(
            f"{where}: truncated record: {len(data)} bytes, shorter than its "
            f"{PREFIX_BYTES}-byte prefix; rebuild it with python -m precompute --force"
        )
    magic, fmt, header_len, header_crc = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise CorruptRecord(f"{where}: not an LER basis record (bad magic {bytes(magic)!r})")
    if fmt not in _READABLE_FORMATS:
        raise CorruptRecord(
            f"{where}: record format version {fmt}, this program reads versions "
            f"{sorted(_READABLE_FORMATS)}; rebuild it with python -m precompute --force"
        )
    end = PREFIX_BYTES + header_len
    if len(data) < end:
        raise CorruptRecord(
            f"{where}: truncated record: {len(data)} bytes, its header alone needs {end}"
        )
    header_bytes = data[PREFIX_BYTES:end]
    if zlib.crc32(header_bytes) != header_crc:
        raise CorruptRecord(f"{where}: header checksum mismatch (the header bytes are damaged)")
    try:
        header = json.loads(bytes(header_bytes))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptRecord(f"{where}: header is not valid JSON: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != "ler-basis":
        raise CorruptRecord(f"{where}: header does not describe an LER basis record")
    if header.get("format_version") != fmt:
        raise CorruptRecord(f"{where}: header format version disagrees with the prefix's {fmt}")
    return header


def header_length(prefix: bytes | memoryview) -> int:
    """Return how many leading bytes of a record hold its prefix and header.

    ``prefix`` must hold at least :data:`PREFIX_BYTES` bytes; its magic is not checked here.
    """
    if len(prefix) < PREFIX_BYTES:
        raise CorruptRecord(f"truncated record: {len(prefix)} bytes, shorter than its prefix")
    return PREFIX_BYTES + int(_PREFIX.unpack_from(prefix)[2])


def _info_of(header: Mapping[str, Any], where: str) -> VersionInfo:
    try:
        info = VersionInfo(
            ler_id=str(header["ler_id"]),
            version=str(header["version"]),
            created_at=str(header["created_at"]),
            fingerprint=str(header["fingerprint"]),
            rank=int(header["rank"]),
            n_elements=int(header["n_elements"]),
            n_samples=int(header["n_samples"]),
            metadata=dict(header["metadata"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptRecord(f"{where}: header lacks or garbles field {exc}") from None
    return info


def record_length(prefix_and_header: bytes | memoryview, where: str = "record") -> int | None:
    """Return the whole record's length in bytes that its header gives (None if it gives none).

    ``prefix_and_header`` must hold at least the prefix and the header; they are checked.
    """
    data = memoryview(prefix_and_header)
    if len(data) < header_length(data):
        return None
    header = _parse_header(data, where)
    payload = header.get("payload_bytes")
    if not isinstance(payload, int) or payload < 0:
        return None
    return _align(header_length(data)) + payload


def decode_info(prefix_and_header: bytes | memoryview, where: str = "record") -> VersionInfo:
    """Return the :class:`VersionInfo` in a record's header (arrays not read nor checked).

    Parameters
    ----------
    prefix_and_header : bytes
        At least the record's first :func:`header_length` bytes.
    where : str
        Names the record in error messages (a path, a Redis key).
    """
    return _info_of(_parse_header(prefix_and_header, where), where)


def info_to_json(info: VersionInfo) -> bytes:
    """Return ``info`` as compact UTF-8 JSON (the stores' small pointer records)."""
    return json.dumps(_info_fields(info), allow_nan=False, separators=(",", ":")).encode()


def info_from_json(data: bytes | str, where: str = "pointer") -> VersionInfo:
    """Return the :class:`VersionInfo` of :func:`info_to_json`'s output, or raise CorruptRecord."""
    try:
        header = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptRecord(f"{where}: not valid JSON: {exc}") from None
    if not isinstance(header, dict):
        raise CorruptRecord(f"{where}: expected a JSON object")
    return _info_of(header, where)


def _check_arrays(header: Mapping[str, Any], where: str) -> dict[str, dict[str, Any]]:
    """Return the header's array entries by name, checked against the format."""
    entries = header.get("arrays")
    if not isinstance(entries, list):
        raise CorruptRecord(f"{where}: header has no array table")
    layout = _READABLE_FORMATS[header["format_version"]]
    by_name = {e.get("name"): e for e in entries if isinstance(e, dict)}
    expected = {spec.name for spec in layout}
    if set(by_name) != expected or len(entries) != len(expected):
        raise CorruptRecord(
            f"{where}: arrays {sorted(map(str, by_name))}, expected {sorted(expected)}"
        )
    sizes = {
        "N": header.get("n_elements"),
        "Q": header.get("n_samples"),
        "M": header.get("n_columns"),
        "r": header.get("rank"),
        "m": None,
    }
    for spec in layout:
        entry = by_name[spec.name]
        if entry.get("dtype") != spec.dtype:
            raise CorruptRecord(
                f"{where}: array {spec.name} has dtype {entry.get('dtype')!r}, expected "
                f"{spec.dtype!r}"
            )
        if entry.get("order") != spec.order:
            raise CorruptRecord(
                f"{where}: array {spec.name} has order {entry.get('order')!r}, expected "
                f"{spec.order!r}"
            )
        shape = entry.get("shape")
        if (
            not isinstance(shape, list)
            or len(shape) != len(spec.shape)
            or not all(isinstance(n, int) and n >= 0 for n in shape)
        ):
            raise CorruptRecord(f"{where}: array {spec.name} has an invalid shape {shape!r}")
        for symbol, n in zip(spec.shape, shape, strict=True):
            want = int(symbol) if symbol.isdigit() else sizes[symbol]
            if want is None:
                sizes[symbol] = n
            elif n != want:
                raise CorruptRecord(
                    f"{where}: array {spec.name} has shape {tuple(shape)}, inconsistent with "
                    f"{symbol}={want}"
                )
        itemsize = np.dtype(spec.dtype).itemsize
        if entry.get("nbytes") != math.prod(shape) * itemsize:
            raise CorruptRecord(f"{where}: array {spec.name} has a wrong byte count")
        offset = entry.get("offset")
        if not isinstance(offset, int) or offset < 0 or offset % ALIGNMENT:
            raise CorruptRecord(f"{where}: array {spec.name} has an invalid offset {offset!r}")
        if offset + entry["nbytes"] > header.get("payload_bytes", -1):
            raise CorruptRecord(f"{where}: array {spec.name} runs past the payload")
    if sizes["m"] is not None and sizes["r"] is not None and sizes["m"] < sizes["r"]:
        raise CorruptRecord(f"{where}: fewer singular values than the rank")
    return by_name


def decode(
    record: bytes | bytearray | memoryview, where: str = "record"
) -> tuple[VersionInfo, LerBasis]:
    """Return ``(info, basis)`` of a record, after checking every byte of it.

    The arrays are read-only views into ``record`` (no copy), bit for bit what
    was encoded.

    Parameters
    ----------
    record : bytes-like
        The whole record, as :func:`encode` returned it.
    where : str
        Names the record in error messages (a path, a Redis key).

    Raises
    ------
    CorruptRecord
        Naming the failed check: magic, format version, header checksum or
        JSON, an unexpected array, dtype, order or shape, truncation or extra
        bytes, payload checksum.
    """
    data = memoryview(record)
    header = _parse_header(data, where)
    info = _info_of(header, where)
    entries = _check_arrays(header, where)
    payload_start = _align(header_length(data))
    payload_bytes = header["payload_bytes"]
    if not isinstance(payload_bytes, int) or payload_bytes < 0:
        raise CorruptRecord(f"{where}: invalid payload length {payload_bytes!r}")
    expected = payload_start + payload_bytes
    if len(data) != expected:
        state = "truncated" if len(data) < expected else "longer than its header says"
        raise CorruptRecord(
            f"{where}: record {state}: {len(data)} bytes, expected {expected}; rebuild it with "
            f"python -m precompute --force"
        )
    payload = data[payload_start:]
    if hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise CorruptRecord(f"{where}: payload checksum mismatch (the array bytes are damaged)")
    arrays: dict[str, np.ndarray] = {}
    for spec in _READABLE_FORMATS[header["format_version"]]:
        entry = entries[spec.name]
        arr = np.frombuffer(
            payload,
            dtype=np.dtype(spec.dtype),
            count=math.prod(entry["shape"]),
            offset=entry["offset"],
        ).reshape(entry["shape"], order=spec.order)
        arrays[spec.name] = arr
    try:
        radio = Radio.from_dict(arrays["elements_wl"], header.get("radio") or {})
        basis = LerBasis(
            radio=radio,
            points_wl=arrays["points_wl"],
            B=arrays["B"],
            S=arrays["S"],
            singular_values=arrays["singular_values"],
            sigma_rel_threshold=float(header["sigma_rel_threshold"]),
            residual=float(header["residual"]),
            fingerprint=info.fingerprint,
            method=str(header["method"]),
            power_scale=float(header.get("power_scale", 1.0)),
            spread_wl=float(header.get("spread_wl", 0.0)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptRecord(f"{where}: record does not form a valid basis: {exc}") from None
    return info, basis
