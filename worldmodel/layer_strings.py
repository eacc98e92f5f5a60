"""The compact VDVAE architecture strings: parsing and checking encoder, decoder and width strings.

Encoder ``"64x2,64d2,32x2,32d2,...,4d4,1x2"``: ``RxN`` is N residual blocks at resolution R, ``RdK`` one block at
resolution R followed by average pooling by K. Decoder ``"1x1,4m1,4x2,8m4,..."``: ``RxN`` is N latent blocks at
resolution R, ``RmS`` one latent block at R whose input is the resolution-S state upsampled (the "mix-in").
Widths ``"64:32,32:64,16:128"`` map resolution to channel count.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_TOKEN = re.compile(r"^(\d+)([xdm])(\d+)$")


@dataclass(frozen=True)
class EncoderLayer:
    """One encoder residual block at ``resolution``, average-pooled by ``down_rate`` afterwards (None: none)."""

    resolution: int
    down_rate: int | None


@dataclass(frozen=True)
class DecoderLayer:
    """One decoder latent block at ``resolution``; ``mixin`` names the lower resolution it upsamples from."""

    resolution: int
    mixin: int | None


def _tokens(spec: str, allowed: str, what: str) -> list[tuple[int, str, int]]:
    if not spec or not spec.strip():
        raise ValueError(f"{what} string is empty")
    out: list[tuple[int, str, int]] = []
    for raw in spec.split(","):
        token = raw.strip()
        match = _TOKEN.match(token)
        if match is None or match.group(2) not in allowed:
            raise ValueError(f"bad {what} token {token!r}; expected R{'|R'.join(allowed)}N like '32{allowed[0]}2'")
        res, kind, num = int(match.group(1)), match.group(2), int(match.group(3))
        if res < 1 or num < 1:
            raise ValueError(f"bad {what} token {token!r}: numbers must be positive")
        out.append((res, kind, num))
    return out


def parse_encoder(spec: str) -> list[EncoderLayer]:
    """Parse an encoder string; checks that each block's resolution follows from the previous downsampling."""
    layers: list[EncoderLayer] = []
    current: int | None = None
    for res, kind, num in _tokens(spec, "xd", "encoder"):
        if current is not None and res != current:
            raise ValueError(f"encoder block at resolution {res} follows resolution {current}")
        if kind == "x":
            layers.extend(EncoderLayer(res, None) for _ in range(num))
            current = res
        else:
            if res % num != 0:
                raise ValueError(f"encoder token {res}d{num}: {res} is not divisible by {num}")
            layers.append(EncoderLayer(res, num))
            current = res // num
    return layers


def parse_decoder(spec: str) -> list[DecoderLayer]:
    """Parse a decoder string; a mix-in must name a resolution already produced, and resolutions only grow."""
    layers: list[DecoderLayer] = []
    seen: set[int] = set()
    current: int | None = None
    for res, kind, num in _tokens(spec, "xm", "decoder"):
        if kind == "x":
            if current is not None and res != current:
                raise ValueError(f"decoder token {res}x{num} changes resolution without a mix-in ({current} -> {res})")
            layers.extend(DecoderLayer(res, None) for _ in range(num))
        else:
            if num not in seen:
                raise ValueError(f"decoder token {res}m{num} mixes in resolution {num}, which comes later or never")
            if res <= num or res % num != 0:
                raise ValueError(f"decoder token {res}m{num}: must upsample by an integer factor")
            layers.append(DecoderLayer(res, num))
        current = res
        seen.add(res)
    return layers


def parse_widths(spec: str) -> dict[int, int]:
    """``"64:32,32:64"`` to ``{64: 32, 32: 64}``."""
    widths: dict[int, int] = {}
    for raw in spec.split(","):
        token = raw.strip()
        parts = token.split(":")
        if len(parts) != 2 or not parts[0].isdigit() or not parts[1].isdigit():
            raise ValueError(f"bad width token {token!r}; expected 'resolution:width' like '32:64'")
        res, width = int(parts[0]), int(parts[1])
        if res < 1 or width < 1:
            raise ValueError(f"bad width token {token!r}: numbers must be positive")
        widths[res] = width
    return widths


def encoder_resolutions(layers: list[EncoderLayer]) -> set[int]:
    """Every resolution an encoder produces an activation at (its input resolution included)."""
    out: set[int] = set()
    for layer in layers:
        out.add(layer.resolution)
        if layer.down_rate is not None:
            out.add(layer.resolution // layer.down_rate)
    return out
