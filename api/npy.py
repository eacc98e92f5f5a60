"""Safe ``.npy`` on the wire: parse the header first, check dtype, shape and length, then view the bytes.

``np.load`` on a stream allocates whatever element count the header claims before reading, so a 100-byte body
could ask for terabytes. Here nothing is allocated until the header is known to describe exactly the bytes that
came, with a numeric dtype and a sane shape; pickles are never loaded.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
import threading

import numpy as np
from numpy.lib import format as npy_format
from numpy.typing import NDArray

from api.problems import ApiProblem

NPY_MEDIA_TYPE = "application/x-npy"
_MAX_HEADER = 4096  # a (C, H, W) header is about 100 bytes
_NUMERIC_KINDS = "biuf"
# numpy parses a .npy header with ast.literal_eval. CPython 3.11 keeps the AST builder's recursion depth in
# interpreter-wide state, so two request threads parsing at once can fail with "SystemError: AST constructor
# recursion depth mismatch" (seen in CI as a 500 under concurrent POST /v1/sample; CPython gh-106905). A header
# is a few hundred bytes, so parsing them one at a time is negligible beside the request it belongs to.
_HEADER_LOCK = threading.Lock()


def _invalid(detail: str) -> ApiProblem:
    return ApiProblem(422, "invalid-npy", "Invalid .npy array", detail)


def decode_npy(data: bytes, max_elements: int, max_ndim: int = 3, what: str = "array") -> NDArray[np.generic]:
    """Bytes of one ``.npy`` file → a read-only numeric array; ``ApiProblem`` 422 for anything else."""
    if not data.startswith(b"\x93NUMPY"):
        raise _invalid(f"{what} is not a .npy array (no NUMPY magic)")
    stream = io.BytesIO(data)
    try:
        version = npy_format.read_magic(stream)
        with _HEADER_LOCK:
            if version == (1, 0):
                shape, fortran, dtype = npy_format.read_array_header_1_0(stream, max_header_size=_MAX_HEADER)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = npy_format.read_array_header_2_0(stream, max_header_size=_MAX_HEADER)
            else:
                raise _invalid(f"{what}: unsupported .npy version {version}")
    except ApiProblem:
        raise
    except (ValueError, SyntaxError, TypeError, EOFError) as exc:
        raise _invalid(f"{what}: malformed .npy header ({exc})") from exc
    if dtype.hasobject or dtype.kind not in _NUMERIC_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise _invalid(f"{what} must hold numbers (bool, int, uint or float), got dtype {dtype}")
    if not 1 <= len(shape) <= max_ndim or any(not isinstance(d, int) or d < 0 for d in shape):
        raise _invalid(f"{what} has shape {shape}; expected 1 to {max_ndim} non-negative dimensions")
    count = math.prod(shape)
    if count > max_elements:
        raise _invalid(f"{what} has {count} elements; at most {max_elements} are accepted")
    offset = stream.tell()
    if len(data) - offset != count * dtype.itemsize:
        raise _invalid(f"{what}: header promises {count * dtype.itemsize} data bytes, body holds {len(data) - offset}")
    flat = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return flat.reshape(shape, order="F" if fortran else "C")


def encode_npy(array: NDArray[np.generic]) -> bytes:
    buf = io.BytesIO()
    npy_format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def decode_b64_npy(text: str, max_elements: int, max_ndim: int = 3, what: str = "array") -> NDArray[np.generic]:
    """Base64 (standard alphabet, padding required) of a ``.npy`` file → array; 422 problems otherwise."""
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError) as exc:
        raise _invalid(f"{what} is not valid base64 ({exc})") from exc
    return decode_npy(raw, max_elements, max_ndim, what)


def encode_b64_npy(array: NDArray[np.generic]) -> str:
    return base64.b64encode(encode_npy(array)).decode("ascii")
