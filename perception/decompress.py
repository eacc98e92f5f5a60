"""Bounded decompression of MCAP chunk payloads.

The mcap library inflates a chunk to whatever the file claims; here the output is capped at the chunk's declared
uncompressed size (itself checked against the caps before this is called), so a chunk that lies about its size
is refused after at most ``declared + 1`` bytes of output instead of exhausting memory.
"""

from __future__ import annotations

import zlib

import lz4.frame
import zstandard

from perception.errors import DecompressionBombError, InvalidLogError

SUPPORTED_COMPRESSIONS = ("", "zstd", "lz4")


class CorruptChunkError(InvalidLogError):
    """A chunk payload does not decompress, or fails its CRC. Readers skip such chunks and report ``partial``."""


def inflate_chunk(
    compression: str, payload: bytes | memoryview, declared_size: int, crc: int = 0, where: str = "chunk"
) -> bytes | bytearray:
    """Decompress ``payload`` to exactly ``declared_size`` bytes or raise.

    Raises ``DecompressionBombError`` when the payload inflates beyond its declared size, ``CorruptChunkError``
    when it is malformed, shorter than declared or fails a non-zero CRC.
    """
    if compression == "":
        if len(payload) != declared_size:
            raise CorruptChunkError(f"{where}: uncompressed payload is {len(payload)} bytes, declared {declared_size}")
        data: bytes | bytearray = bytes(payload)
    elif compression == "zstd":
        data = _inflate_zstd(payload, declared_size, where)
    elif compression == "lz4":
        data = _inflate_lz4(payload, declared_size, where)
    else:
        raise InvalidLogError(f"{where}: unsupported compression {compression!r} (supported: zstd, lz4, none)")
    if crc and zlib.crc32(data) != crc:
        raise CorruptChunkError(f"{where}: CRC mismatch")
    return data


def _inflate_zstd(payload: bytes | memoryview, declared_size: int, where: str) -> bytearray:
    out = bytearray(declared_size + 1)  # one spare byte detects a payload longer than declared
    filled = 0
    try:
        with (
            memoryview(out) as view,
            zstandard.ZstdDecompressor().stream_reader(payload, read_across_frames=True) as reader,
        ):
            while filled < len(out):
                got = reader.readinto(view[filled:])
                if not got:
                    break
                filled += got
    except zstandard.ZstdError as exc:
        raise CorruptChunkError(f"{where}: zstd payload is corrupt ({exc})") from exc
    return _checked(out, filled, declared_size, where)


def _inflate_lz4(payload: bytes | memoryview, declared_size: int, where: str) -> bytearray:
    decompressor = lz4.frame.LZ4FrameDecompressor()
    try:
        data = decompressor.decompress(bytes(payload), max_length=declared_size + 1)
    except RuntimeError as exc:  # lz4 raises RuntimeError on malformed frames
        raise CorruptChunkError(f"{where}: lz4 payload is corrupt ({exc})") from exc
    if len(data) <= declared_size and not decompressor.eof:
        raise CorruptChunkError(f"{where}: lz4 payload ends early ({len(data)} of {declared_size} bytes)")
    return _checked(bytearray(data), len(data), declared_size, where)


def _checked(out: bytearray, filled: int, declared_size: int, where: str) -> bytearray:
    if filled > declared_size:
        raise DecompressionBombError(f"{where}: payload inflates beyond its declared {declared_size} bytes; refused")
    if filled < declared_size:
        raise CorruptChunkError(f"{where}: payload inflates to {filled} bytes, declared {declared_size}")
    del out[declared_size:]  # drops the spare byte in place; returning the bytearray avoids a copy of the chunk
    return out


def lzf_decompress(payload: bytes | memoryview, declared_size: int, where: str = "payload") -> bytes:
    """Inflate an LZF block (the compression of PCD ``binary_compressed``) to exactly ``declared_size`` bytes.

    The output never grows past ``declared_size`` (the caller bounds that first), so a lying header cannot
    exhaust memory; a back reference before the start or past the end raises ``CorruptChunkError``.
    """
    src = bytes(payload)
    out = bytearray(declared_size)
    i = o = 0
    n = len(src)
    try:
        while i < n:
            ctrl = src[i]
            i += 1
            if ctrl < 32:  # a literal run of ctrl + 1 bytes
                run = ctrl + 1
                if i + run > n or o + run > declared_size:
                    raise CorruptChunkError(f"{where}: LZF literal runs past the end")
                out[o : o + run] = src[i : i + run]
                i += run
                o += run
                continue
            length = ctrl >> 5
            if length == 7:
                length += src[i]
                i += 1
            ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
            i += 1
            length += 2
            if ref < 0 or o + length > declared_size:
                raise CorruptChunkError(f"{where}: LZF back reference outside the output")
            if ref + length <= o:  # no overlap: one slice copy
                out[o : o + length] = out[ref : ref + length]
                o += length
            else:  # an overlapping reference repeats the bytes just written, one at a time
                for _ in range(length):
                    out[o] = out[ref]
                    o += 1
                    ref += 1
    except IndexError as exc:
        raise CorruptChunkError(f"{where}: LZF stream ends inside a back reference") from exc
    if o != declared_size:
        raise CorruptChunkError(f"{where}: LZF inflates to {o} bytes, declared {declared_size}")
    return bytes(out)
