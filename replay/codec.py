"""The byte format of one blob: a small header that is validated on every read, then one zstd frame of arrays.

Layout (little-endian)::

    "PWMB" | version u8 | compression u8 | n_arrays u8 | reserved u8 | raw_len u64 | payload_len u64
    per array: name_len u8 | name (ascii) | encoding u8 | ndim u8 | dims u32 * ndim
    payload: zstd frame of the arrays' encoded bytes, concatenated in table order

Probability channels are stored as ``round(x * 254)`` in one byte: 254 levels keep 0, 0.5 (unseen road) and 1
exact, the error stays below 0.002 (finer than the world model's 8-bit discretised likelihood), and a 256² sample
decodes in well under a millisecond, which float16 (byte-shuffled or not) does not. float16 and float32 remain
available for arrays that need them (the trajectory is float32).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
import zstandard
from numpy.typing import NDArray

from replay.errors import BlobError

MAGIC = b"PWMB"
FORMAT_VERSION = 1
COMPRESSION_ZSTD = 1
QUANT_LEVELS = 254  # even, so 0.5 is exactly representable

_HEAD = struct.Struct("<4sBBBBQQ")
MAX_ARRAYS = 16
MAX_NDIM = 4
# Refuse headers that declare more than this (a forged or corrupt header must not make us allocate gigabytes).
MAX_RAW_BYTES = 256 * 2**20


class Encoding(IntEnum):
    """How one array is stored."""

    FLOAT32 = 0
    QUANT_U8 = 1  # probabilities in [0, 1] as round(x * 254)
    FLOAT16 = 2


_ITEMSIZE = {Encoding.FLOAT32: 4, Encoding.QUANT_U8: 1, Encoding.FLOAT16: 2}
_DTYPE: dict[Encoding, np.dtype[Any]] = {
    Encoding.FLOAT32: np.dtype("<f4"),
    Encoding.QUANT_U8: np.dtype("u1"),
    Encoding.FLOAT16: np.dtype("<f2"),
}


@dataclass(frozen=True)
class ArraySpec:
    """One entry of a blob's array table."""

    name: str
    encoding: Encoding
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * _ITEMSIZE[self.encoding]


def _encode_array(array: NDArray[np.floating], encoding: Encoding) -> bytes:
    if encoding is Encoding.QUANT_U8:
        # Inputs are validated to lie in [0, 1]; +0.5 then truncation rounds half up without a second pass.
        scaled = np.multiply(array, np.float32(QUANT_LEVELS), dtype=np.float32)
        scaled += np.float32(0.5)
        return scaled.astype(np.uint8).tobytes()
    return np.ascontiguousarray(array, dtype=_DTYPE[encoding]).tobytes()


def encode(arrays: Sequence[tuple[str, NDArray[np.floating], Encoding]], level: int = 1) -> bytes:
    """Serialise named arrays into one blob (deterministic: equal inputs give equal bytes)."""
    if not 0 < len(arrays) <= MAX_ARRAYS:
        raise BlobError(f"a blob holds 1..{MAX_ARRAYS} arrays, got {len(arrays)}")
    table = bytearray()
    parts: list[bytes] = []
    for name, array, encoding in arrays:
        raw_name = name.encode("ascii")
        if not 0 < len(raw_name) < 256 or array.ndim > MAX_NDIM:
            raise BlobError(f"cannot store array {name!r} of shape {array.shape}")
        table += struct.pack("<B", len(raw_name)) + raw_name
        table += struct.pack(f"<BB{array.ndim}I", int(encoding), array.ndim, *array.shape)
        parts.append(_encode_array(array, encoding))
    raw = b"".join(parts)
    payload = zstandard.ZstdCompressor(level=level, write_content_size=True).compress(raw)
    head = _HEAD.pack(MAGIC, FORMAT_VERSION, COMPRESSION_ZSTD, len(arrays), 0, len(raw), len(payload))
    return head + bytes(table) + payload


def parse_header(data: bytes) -> tuple[list[ArraySpec], int, int]:
    """The array table, the payload offset and the raw length; ``BlobError`` for anything torn or implausible."""
    if len(data) < _HEAD.size:
        raise BlobError(f"blob of {len(data)} bytes is shorter than its header")
    magic, version, compression, n_arrays, _reserved, raw_len, payload_len = _HEAD.unpack_from(data, 0)
    if magic != MAGIC:
        raise BlobError("not a pwm blob (bad magic)")
    if version != FORMAT_VERSION or compression != COMPRESSION_ZSTD:
        raise BlobError(f"unsupported blob format {version}/{compression}")
    if not 0 < n_arrays <= MAX_ARRAYS or raw_len > MAX_RAW_BYTES:
        raise BlobError(f"implausible blob header ({n_arrays} arrays, {raw_len} raw bytes)")
    offset = _HEAD.size
    specs: list[ArraySpec] = []
    try:
        for _ in range(n_arrays):
            (name_len,) = struct.unpack_from("<B", data, offset)
            name = data[offset + 1 : offset + 1 + name_len].decode("ascii")
            offset += 1 + name_len
            encoding_code, ndim = struct.unpack_from("<BB", data, offset)
            if ndim > MAX_NDIM:
                raise BlobError(f"implausible array rank {ndim}")
            shape = struct.unpack_from(f"<{ndim}I", data, offset + 2)
            offset += 2 + 4 * ndim
            specs.append(ArraySpec(name, Encoding(encoding_code), tuple(int(d) for d in shape)))
    except (struct.error, UnicodeDecodeError, ValueError) as exc:
        raise BlobError(f"corrupt blob array table: {exc}") from exc
    if sum(s.nbytes for s in specs) != raw_len:
        raise BlobError("blob array table does not match its declared size")
    if offset + payload_len != len(data):
        raise BlobError(f"torn blob: {len(data)} bytes, header promises {offset + payload_len}")
    return specs, offset, raw_len


def decode(data: bytes, out: Mapping[str, NDArray[np.float32]] | None = None) -> dict[str, NDArray[np.float32]]:
    """Arrays of a blob as float32; names in ``out`` are written into the given arrays (no extra copy)."""
    specs, offset, raw_len = parse_header(data)
    try:
        raw = zstandard.ZstdDecompressor().decompress(data[offset:], max_output_size=raw_len)
    except zstandard.ZstdError as exc:
        raise BlobError(f"corrupt blob payload: {exc}") from exc
    if len(raw) != raw_len:
        raise BlobError(f"blob payload inflates to {len(raw)} bytes, header says {raw_len}")
    result: dict[str, NDArray[np.float32]] = {}
    position = 0
    for spec in specs:
        stored = np.frombuffer(
            raw, dtype=_DTYPE[spec.encoding], count=spec.nbytes // _ITEMSIZE[spec.encoding], offset=position
        )
        stored = stored.reshape(spec.shape)
        position += spec.nbytes
        target = out.get(spec.name) if out is not None else None
        if target is None:
            target = np.empty(spec.shape, dtype=np.float32)
        elif target.shape != spec.shape:
            raise BlobError(f"array {spec.name!r} has shape {spec.shape}, expected {target.shape}")
        if spec.encoding is Encoding.QUANT_U8:
            # Division (not multiplication by 1/254) is correctly rounded, so 127 -> 0.5 and 254 -> 1.0 exactly.
            np.divide(stored, np.float32(QUANT_LEVELS), out=target, casting="unsafe")
        else:
            target[...] = stored
        result[spec.name] = target
    return result


# ---- the two kinds of blob the buffer writes ---------------------------------------------------------------
def encode_sample(
    x_past: NDArray[np.floating], x_full: NDArray[np.floating], trajectory: NDArray[np.floating], level: int = 1
) -> bytes:
    """A sample blob: both states quantised, the trajectory as float32."""
    return encode(
        [
            ("x_past", x_past, Encoding.QUANT_U8),
            ("x_full", x_full, Encoding.QUANT_U8),
            ("trajectory", trajectory, Encoding.FLOAT32),
        ],
        level,
    )


def encode_x_star(x_star: NDArray[np.floating], level: int = 1) -> bytes:
    """A pseudo-ground-truth blob."""
    return encode([("x_star", x_star, Encoding.QUANT_U8)], level)
