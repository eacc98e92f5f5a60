"""``replay.queries``: the service layer's reads of the buffer's tables, on SQLite and PostgreSQL."""

from __future__ import annotations

from replay import queries
from replay.buffer import ReplayBuffer
from replay.db import session_factory
from tests.replay.helpers import fake_sha, make_sample


def test_new_samples_by_insertion_seq(buffer: ReplayBuffer) -> None:
    factory = session_factory(buffer.engine)
    assert queries.newest_seq(factory) == queries.BEFORE_FIRST_SEQ
    assert queries.count_new(factory, queries.BEFORE_FIRST_SEQ) == 0
    first = buffer.register_log(fake_sha("a"), "a.mcap", 10)
    ids = buffer.add(first.id, [make_sample(i) for i in range(5)])
    assert queries.newest_seq(factory) == 4
    assert queries.newest_seq(factory, split="val") == queries.BEFORE_FIRST_SEQ
    assert queries.count_new(factory, 1) == 3
    assert queries.count_new(factory, 1, until_seq=3) == 2
    assert queries.new_sample_ids(factory, 1, 3) == ids[2:4]
    assert queries.count_samples(factory, "train") == 5
    assert queries.count_samples(factory, "val") == 0


def test_log_records(buffer: ReplayBuffer) -> None:
    factory = session_factory(buffer.engine)
    assert queries.count_logs(factory) == 0
    assert queries.log_id_for(factory, fake_sha("a")) is None
    a = buffer.register_log(fake_sha("a"), "a.mcap", 10)
    b = buffer.register_log(fake_sha("b"), "b.mcap", 20, path="/logs/b.mcap")
    assert queries.count_logs(factory) == 2
    assert queries.log_id_for(factory, fake_sha("b")) == b.id
    record = queries.log_record(factory, b.id)
    assert record is not None
    assert (record.original_name, record.size_bytes, record.path, record.status) == (
        "b.mcap",
        20,
        "/logs/b.mcap",
        "queued",
    )
    assert queries.log_record(factory, b.id + 100) is None
    assert [r.id for r in queries.recent_logs(factory)] == [b.id, a.id]
    assert [r.id for r in queries.recent_logs(factory, limit=1, offset=1)] == [a.id]
