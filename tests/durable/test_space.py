"""``is_disk_full``: what each writer raises on a real full filesystem is recognised, and nothing else is."""

from __future__ import annotations

import errno
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from durable import is_disk_full, write_file_atomically
from tests.small_disk import small_disk


def _raised(action: Callable[[], object]) -> BaseException:
    with pytest.raises(Exception) as caught:
        action()
    return caught.value


def test_every_writer_on_a_full_disk_says_disk_full(tmp_path: Path) -> None:
    import torch
    from safetensors.torch import save_file

    source = tmp_path / "checkpoint"
    source.mkdir()
    (source / "weights.bin").write_bytes(b"w" * 2**20)
    with small_disk(tmp_path / "disk", 4 * 2**20) as disk:
        disk.fill(leave_bytes=64 * 1024)
        errors = {
            "os": _raised(lambda: write_file_atomically(disk.path / "a", b"x" * 2**20)),
            "copytree": _raised(lambda: shutil.copytree(source, disk.path / "copy")),
            "safetensors": _raised(lambda: save_file({"w": torch.zeros(2**18)}, disk.path / "w.safetensors")),
        }
        assert {name: is_disk_full(exc) for name, exc in errors.items()} == dict.fromkeys(errors, True)
        assert {type(exc).__name__ for exc in errors.values()} == {"OSError", "Error", "SafetensorError"}
        disk.free()
        write_file_atomically(disk.path / "a", b"x" * 2**20)  # room again


def test_a_wrapped_full_disk_is_found_through_its_cause_and_other_errors_are_not() -> None:
    class StoreError(Exception):
        pass

    try:
        try:
            raise OSError(errno.EDQUOT, "quota")
        except OSError as exc:
            raise StoreError("cannot write object a/b") from exc
    except StoreError as wrapped:
        assert is_disk_full(wrapped)
    assert not is_disk_full(OSError(errno.ENOENT, "No such file or directory"))
    assert not is_disk_full(PermissionError(errno.EACCES, "Permission denied"))
    assert not is_disk_full(ValueError("bad input"))
