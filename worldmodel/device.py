"""Which torch device the world model runs on: ``"auto"`` picks CUDA when present, else the CPU."""

from __future__ import annotations

import torch

from worldmodel.errors import InvalidRequestError


def resolve_device(device: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"`` → ``cuda:<local_rank>`` when CUDA is available, else ``cpu``; explicit names are checked."""
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        return torch.device("cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as exc:
        raise InvalidRequestError(f"unknown device {device!r}: {exc}") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InvalidRequestError(f"device {device!r} requested but CUDA is not available")
    if resolved.type not in {"cpu", "cuda"}:
        raise InvalidRequestError(f"device {device!r} is not supported (cpu, cuda or auto)")
    return resolved
