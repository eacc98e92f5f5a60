"""The validation split is never empty once a buffer holds two logs, whatever the hash says (issue 27): without
a validation log the promotion gate has nothing to score a candidate on."""

from __future__ import annotations

import hashlib
from pathlib import Path

from replay.buffer import BufferConfig, ReplayBuffer, assign_split
from tests.replay.helpers import make_sample


def _shas_hashed_to(split: str, n: int, val_fraction: float, seed: int) -> list[str]:
    found: list[str] = []
    i = 0
    while len(found) < n:
        sha = hashlib.sha256(f"drive-{i}".encode()).hexdigest()
        if assign_split(sha, val_fraction, seed) == split:
            found.append(sha)
        i += 1
    return found


def test_the_second_log_joins_validation_when_the_hash_sends_every_log_to_training(db_url: str, data_dir: Path) -> None:
    shas = _shas_hashed_to("train", 4, val_fraction=0.2, seed=0)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.2, seed=0)) as buf:
        splits = [buf.register_log(sha, f"{i}.mcap", 1).split for i, sha in enumerate(shas)]
        # The first alone stays where the hash put it; the second fills the empty split; later ones follow the hash.
        assert splits == ["train", "val", "train", "train"]
        assert [log.split for log in buf.logs()] == splits  # stored, not just returned
        assert buf.register_log(shas[1], "again.mcap", 1).split == "val"  # fixed at first registration


def test_the_first_log_trains_and_a_hashed_validation_log_later_needs_no_correction(
    db_url: str, data_dir: Path
) -> None:
    val_shas = _shas_hashed_to("val", 2, val_fraction=0.2, seed=0)
    train_shas = _shas_hashed_to("train", 3, val_fraction=0.2, seed=0)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.2, seed=0)) as buf:
        # A user's only drive is trained on, whatever its hash: held out, it would leave nothing to fine-tune on.
        assert buf.register_log(val_shas[0], "first.mcap", 1).split == "train"
        assert buf.register_log(val_shas[1], "v.mcap", 1).split == "val"
        assert [buf.register_log(s, f"{i}.mcap", 1).split for i, s in enumerate(train_shas[:2])] == ["train"] * 2
        # An explicit split is kept as given, even when it leaves validation as it is.
        assert buf.register_log(train_shas[2], "t.mcap", 1, split="train").split == "train"


def test_a_designated_validation_log_first_leaves_the_next_one_to_training(db_url: str, data_dir: Path) -> None:
    val_sha = _shas_hashed_to("val", 2, val_fraction=0.2, seed=0)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.2, seed=0)) as buf:
        assert buf.register_log(val_sha[0], "fixed-val.mcap", 1, split="val").split == "val"
        assert buf.register_log(val_sha[1], "next.mcap", 1).split == "train"  # hashed to val, but none trains yet


def test_no_validation_split_when_the_fraction_is_zero(db_url: str, data_dir: Path) -> None:
    shas = _shas_hashed_to("train", 3, val_fraction=0.2, seed=0)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.0, seed=0)) as buf:
        assert [buf.register_log(s, f"{i}.mcap", 1).split for i, s in enumerate(shas)] == ["train"] * 3


def test_a_validation_log_that_holds_no_states_does_not_fill_the_validation_slot(db_url: str, data_dir: Path) -> None:
    shas = _shas_hashed_to("train", 4, val_fraction=0.2, seed=0)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.2, seed=0)) as buf:
        first, second = (buf.register_log(sha, f"{i}.mcap", 1) for i, sha in enumerate(shas[:2]))
        assert (first.split, second.split) == ("train", "val")
        buf.update_log(second.id, status="too_short")  # shorter than one sample: the gate has nothing from it
        assert buf.register_log(shas[2], "2.mcap", 1).split == "val"
        assert buf.register_log(shas[3], "3.mcap", 1).split == "train"  # a usable validation log now exists


def test_a_log_that_failed_after_storing_samples_still_counts_for_its_split(db_url: str, data_dir: Path) -> None:
    shas = _shas_hashed_to("train", 3, val_fraction=0.2, seed=0)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.2, seed=0)) as buf:
        first, second = (buf.register_log(sha, f"{i}.mcap", 1) for i, sha in enumerate(shas[:2]))
        assert (first.split, second.split) == ("train", "val")
        buf.add(second.id, [make_sample(i, frame=i) for i in range(3)])
        buf.update_log(second.id, status="failed")  # after storing states the gate can score
        assert buf.register_log(shas[2], "2.mcap", 1).split == "train"
