"""Atomic writes: a file or folder appears whole under its final name, or not at all; no temporary leftovers."""

from __future__ import annotations

from pathlib import Path

import pytest

from durable import TMP_PREFIX, atomic_folder, atomic_output, write_file_atomically


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_file_is_replaced_whole_and_no_temporary_file_remains(tmp_path: Path) -> None:
    target = tmp_path / "latest"
    write_file_atomically(target, "step-1\n")
    write_file_atomically(target, b"step-2\n")
    assert target.read_text() == "step-2\n"
    assert _names(tmp_path) == ["latest"]


def test_a_failed_file_write_leaves_the_old_content(tmp_path: Path) -> None:
    target = tmp_path / "pointer"
    write_file_atomically(target, "old\n")
    with pytest.raises(TypeError):
        write_file_atomically(target, 42)  # type: ignore[arg-type]
    assert target.read_text() == "old\n" and _names(tmp_path) == ["pointer"]


def test_a_folder_appears_whole_under_its_final_name(tmp_path: Path) -> None:
    final = tmp_path / "run" / "step-00000001"
    with atomic_folder(final) as tmp:
        assert tmp.parent == final.parent and tmp.name.startswith(TMP_PREFIX) and not final.exists()
        (tmp / "a.json").write_text("{}")
        (tmp / "b.bin").write_bytes(b"\0" * 10)
    assert _names(final) == ["a.json", "b.bin"]
    assert _names(final.parent) == ["step-00000001"]


def test_an_error_inside_the_block_leaves_nothing(tmp_path: Path) -> None:
    final = tmp_path / "v1"
    with pytest.raises(RuntimeError, match="half way"):
        with atomic_folder(final) as tmp:
            (tmp / "a.json").write_text("{}")
            raise RuntimeError("half way")
    assert _names(tmp_path) == []


def test_an_existing_folder_is_kept_or_replaced_as_asked(tmp_path: Path) -> None:
    final = tmp_path / "v1"
    with atomic_folder(final) as tmp:
        (tmp / "first").write_text("1")
    with atomic_folder(final) as tmp:  # same content-addressed name: the folder already there wins
        (tmp / "second").write_text("2")
    assert _names(final) == ["first"]
    with atomic_folder(final, replace=True) as tmp:
        (tmp / "third").write_text("3")
    assert _names(final) == ["third"] and _names(tmp_path) == ["v1"]


def test_a_streamed_file_replaces_the_old_one_whole(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    path.write_bytes(b"old")
    with atomic_output(path) as stream:
        stream.write(b"new ")
        assert path.read_bytes() == b"old"  # nothing visible until the block ends
        stream.write(b"content")
    assert path.read_bytes() == b"new content"
    assert [p.name for p in tmp_path.iterdir()] == ["log.mcap"]


def test_an_error_while_streaming_keeps_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="half way"), atomic_output(path) as stream:
        stream.write(b"partial")
        raise RuntimeError("half way")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["log.mcap"]
    with pytest.raises(ValueError), atomic_output(tmp_path / "new.mcap") as stream:
        raise ValueError
    assert not (tmp_path / "new.mcap").exists()
    assert not any(p.name.startswith(TMP_PREFIX) for p in tmp_path.iterdir())
