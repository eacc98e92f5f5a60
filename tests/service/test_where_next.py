"""The where-next map: a promotion queues the map job, the worker runs it with the promoted model (the shipped
base model, which has learnt roads), and the ranking puts the log whose states were barely observed first.

Two logs drive the same straight path through the same kind of road. In the "seen" log each state saw the half
of its grid behind the ego; in the "unseen" log only the last 6 rows. The model's samples agree where the road
was seen and disagree where it must guess, so the unseen log's tiles must score higher. The unseen log is
registered second: every tie (an untrained model answers 0.5 everywhere, the same entropy in both logs) goes to
the seen log, so a map that ignored the model or the observed mask would fail this test.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from perception.sample import BevSample, SampleMeta
from service.errors import NotFoundError
from service.job_payloads import EvaluatePayload
from service.jobs import JobKind
from service.registry import WORLD_MODEL
from service.settings import Settings, load_settings
from service.where_next import WhereNextValueError, ranking

PWM = Path(sys.executable).with_name("pwm")
REPO = Path(__file__).resolve().parents[2]
GRID = 64
STATES = 6


def _state(i: int, seen_rows: int) -> BevSample:
    """A straight road ahead (column band), seen in the last ``seen_rows`` rows (behind the ego)."""
    full = np.zeros((N_CHANNELS, GRID, GRID), dtype=np.float32)
    full[Channel.ROAD] = 0.02
    full[Channel.ROAD, :, 28:36] = 0.98
    full[Channel.INTENSITY] = full[Channel.ROAD] * 0.3
    full[Channel.OBSERVED] = 1.0
    past = full.copy()
    hidden = slice(0, GRID - seen_rows)
    past[Channel.ROAD, hidden] = UNSEEN_ROAD
    past[Channel.INTENSITY, hidden] = 0.0
    past[Channel.OBSERVED, hidden] = 0.0
    trajectory = np.zeros((4, 3), dtype=np.float32)
    meta = SampleMeta(f"rows-{seen_rows}.mcap", i, i * 10**8, (4.0 * i, 0.0, 0.0), "labels", "log")
    return BevSample(past, full, trajectory, meta)


def _settings(data_dir: Path) -> Settings:
    return load_settings(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'pwm.db'}",
        perception={"grid_size": GRID},
        worldmodel={"device": "cpu", "num_threads": 1},
        road_labeller={"mode": "geometric"},
        base_models={"enabled": True},  # the shipped model: it has learnt roads, so its samples mean something
        scheduler={"enabled": False, "eval_samples": 2, "eval_max_states": 1, "promotion_margin": 1.0},
        where_next={"tile_m": 8.0, "states_per_log": 2, "samples": 6, "visit_scale": 10.0},
    )


@dataclass(frozen=True)
class Mapped:
    settings: Settings
    seen_log: int
    unseen_log: int
    candidate: str
    seconds: float


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mapped]:
    """A buffer of the two logs (and a validation log), a candidate scored and promoted by a real evaluate job,
    and the where-next job that promotion queued, all run by the real worker."""
    from service.assembly import build_worker

    data_dir = tmp_path_factory.mktemp("where-next")
    settings = _settings(data_dir)
    worker, rt = build_worker(settings, name="where-next-test", policy=False)  # registers the base model
    try:
        ids = {}
        for name, rows, split in (("seen", GRID // 2, "train"), ("unseen", 6, "train"), ("val", GRID // 2, "val")):
            sha = hashlib.sha256(name.encode()).hexdigest()
            record = rt.buffer.register_log(sha, f"{name}.mcap", 1, split=split)
            rt.buffer.add(record.id, [_state(i, rows) for i in range(STATES)])
            rt.buffer.update_log(record.id, status="ok")
            ids[name] = record.id
        base = rt.registry.current(WORLD_MODEL)
        assert base is not None
        candidate = rt.registry.register(WORLD_MODEL, "wn-candidate", base.path, base.preset, auto_promote=False)
        rt.queue.enqueue(JobKind.EVALUATE, EvaluatePayload(version=candidate.version).dump(), unique_on="version")
        started = time.monotonic()
        worker.run(until_idle=True)
        seconds = time.monotonic() - started
        yield Mapped(settings, ids["seen"], ids["unseen"], candidate.version, seconds)
    finally:
        rt.close()


def test_a_promotion_queues_the_map_job_and_the_worker_runs_it(mapped: Mapped) -> None:
    from service.runtime import open_runtime

    with open_runtime(mapped.settings, with_buffer=False) as rt:
        assert rt.registry.current(WORLD_MODEL).version == mapped.candidate  # type: ignore[union-attr]
        jobs = rt.queue.recent(kind=JobKind.WHERE_NEXT, limit=5)
        assert [j.status for j in jobs] == ["done"], [j.error for j in jobs]
        assert jobs[0].payload["version"] == mapped.candidate
        assert jobs[0].result["states"] == 6 and jobs[0].result["complete"] is True
        ranked = ranking(rt.factory, 3)
    assert ranked.map.model_version == mapped.candidate


def test_the_barely_observed_log_ranks_first(mapped: Mapped) -> None:
    from service.runtime import open_runtime

    with open_runtime(mapped.settings, with_buffer=False) as rt:
        top = ranking(rt.factory, 3).places
        every = ranking(rt.factory, 1000).places
    assert top[0].log_id == mapped.unseen_log, [(p.log_id, p.score) for p in top]
    by_log: dict[int, list[float]] = {}
    for p in every:
        by_log.setdefault(p.log_id, []).append(p.score)
    assert len(by_log) == 3  # the validation log is mapped too: every log of the buffer is
    best3 = {log: float(np.mean(sorted(v)[-3:])) for log, v in by_log.items()}  # each log's three best places
    assert best3[mapped.unseen_log] > max(v for log, v in best3.items() if log != mapped.unseen_log), best3
    best = top[0]
    assert best.states_seen >= 1 and set(best.state_ids) and best.nearest_pose is not None
    # The discount: a tile the log drove through scores below its mean entropy, one never driven at it.
    driven = [p for p in every if p.visits > 0]
    assert driven and all(p.score < p.mean_entropy for p in driven)


def test_coarser_tiles_merge_the_stored_ones_and_bad_values_are_refused(mapped: Mapped) -> None:
    from service.runtime import open_runtime

    with open_runtime(mapped.settings, with_buffer=False) as rt:
        fine = ranking(rt.factory, 1000)
        coarse = ranking(rt.factory, 1000, tile_m=16.0)
        assert coarse.tile_m == 16.0 and 0 < len(coarse.places) < len(fine.places)
        cells = sum(p.cells for p in fine.places)
        assert sum(p.cells for p in coarse.places) == cells
        for top, tile_m in ((0, None), (1001, None), (3, 0.0), (3, -8.0), (3, float("nan")), (3, 12.0)):
            with pytest.raises(WhereNextValueError):
                ranking(rt.factory, top, tile_m)


def test_cli_prints_the_ranking_and_exits_2_on_bad_values(
    mapped: Mapped, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = ["--database-url", mapped.settings.resolved_database_url, "--data-dir", str(mapped.settings.data_dir)]
    env = {"PATH": str(PWM.parent), "PYTHONPATH": str(REPO), "PWM_BASE_MODELS__ENABLED": "false"}
    # Two real processes (each pays an interpreter and its imports): the answer, and a refusal's exit status.
    out = subprocess.run([str(PWM), *db, "where-next", "--top", "2", "--json"], capture_output=True, env=env)
    assert out.returncode == 0, out.stderr.decode()
    answer = json.loads(out.stdout)
    assert [p["log_id"] for p in answer["places"]] == [mapped.unseen_log] * 2
    assert answer["model_version"] == mapped.candidate and answer["stale"] is False
    run = subprocess.run([str(PWM), *db, "where-next", "--tile-m", "12"], capture_output=True, env=env)
    assert run.returncode == 2 and len(run.stderr.decode().strip().splitlines()) == 1, run.stderr
    # The other refusals through the same entry point in this process: argparse's exit, or main's return value.
    for bad in (["--top", "0"], ["--top", "x"], ["--tile-m", "-3"]):
        assert _main_code([*db, "where-next", *bad]) == 2, bad
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, (bad, err)
    empty = ["--database-url", f"sqlite:///{tmp_path / 'empty.db'}", "--data-dir", str(tmp_path)]
    assert _main_code([*empty, "where-next"]) == 2
    assert "no where-next map yet" in capsys.readouterr().err


# Runs in a fresh interpreter: the commands that read the stored map and the buffer's figures, and the help,
# then prints which heavy modules that process loaded.
_READ_ONLY_COMMANDS = """
import json, sys
from cli import main
db = sys.argv[1:]
codes = [main([*db, "where-next", "--top", "2", "--json"]), main([*db, "replay", "stats", "--json"])]
try:
    main(["--help"])
except SystemExit as exc:
    codes.append(exc.code)
print(json.dumps({"codes": codes, "loaded": sorted(m for m in ("torch", "onnxruntime", "scipy") if m in sys.modules)}))
"""


def test_read_only_commands_never_import_torch(mapped: Mapped) -> None:
    """``pwm where-next``, ``pwm replay stats`` and ``pwm --help`` answer without torch: importing it was most of
    such a command's time (docs/where-next.md), so a module-level torch import on their path must not come back.
    Nor scipy: the settings loaded it for the road features' one distance transform (0.2 s of every command)."""
    db = ["--database-url", mapped.settings.resolved_database_url, "--data-dir", str(mapped.settings.data_dir)]
    env = {"PATH": str(PWM.parent), "PYTHONPATH": str(REPO), "PWM_BASE_MODELS__ENABLED": "false"}
    out = subprocess.run([sys.executable, "-c", _READ_ONLY_COMMANDS, *db], capture_output=True, env=env, cwd=REPO)
    assert out.returncode == 0, out.stderr.decode()
    answer = json.loads(out.stdout.decode().strip().splitlines()[-1])
    assert answer == {"codes": [0, 0, 0], "loaded": []}, answer
    assert f'"log_id": {mapped.unseen_log}' in out.stdout.decode()  # the ranking was read, not an error


def _main_code(argv: list[str]) -> object:
    """``pwm ARGV``'s exit status through ``cli.main`` (argparse refuses by raising SystemExit)."""
    from cli import main

    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def test_no_map_is_a_not_found(tmp_path: Path) -> None:
    from service.runtime import open_runtime

    with open_runtime(_settings(tmp_path), with_buffer=False) as rt, pytest.raises(NotFoundError):
        ranking(rt.factory, 3)


def _map_job_settings(tmp_path: Path) -> Settings:
    """No shipped base model; 3 states a log, 2 samples each: a map job small enough to run in the test."""
    base = _settings(tmp_path)
    return base.model_copy(
        update={
            "base_models": base.base_models.model_copy(update={"enabled": False}),
            "where_next": base.where_next.model_copy(update={"states_per_log": 3, "samples": 2}),
        }
    )


def test_sampling_a_logs_states_together_gives_the_map_of_one_call_per_state(tmp_path: Path) -> None:
    """The map job samples a log's states in shared passes (``where_next.batch_samples``); each state keeps its own
    seed, so the map is the one a call per state gives, up to float rounding, whatever the pass size. An untrained
    tiny model (seeded weights): any weights do, the test compares the job with itself."""
    import torch

    from replay import where_next as store
    from service.runtime import open_runtime
    from service.where_next import compute_map
    from worldmodel.hvae import HierarchicalVAE
    from worldmodel.model import WorldModel
    from worldmodel.presets import PRESETS

    settings = _map_job_settings(tmp_path)
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS["tiny"]), "tiny-untrained", torch.device("cpu"))
    maps = []
    passes: list[list[int]] = []  # the progress reports of each run, once per model pass
    with open_runtime(settings) as rt:
        for name, rows in (("seen", GRID // 2), ("unseen", 6)):
            record = rt.buffer.register_log(hashlib.sha256(name.encode()).hexdigest(), f"{name}.mcap", 1, split="train")
            rt.buffer.add(record.id, [_state(i, rows) for i in range(STATES)])
        # One state per pass (2 samples each), two per pass, and every chosen state of a log in one pass.
        for batch_samples, expected_passes in ((2, 6), (4, 4), (64, 2)):
            run = settings.model_copy(
                update={"where_next": settings.where_next.model_copy(update={"batch_samples": batch_samples})}
            )
            passes.append([])
            summary = compute_map(
                run, rt.factory, rt.buffer, model, "tiny-untrained", lambda d, _: passes[-1].append(d)
            )
            assert summary.states == 6 and summary.complete
            assert len(passes[-1]) == expected_passes and passes[-1][-1] == 6
            record_id = store.latest_map(rt.factory).id  # type: ignore[union-attr]
            maps.append({(t.log_id, t.ix, t.iy): t for t in store.map_tiles(rt.factory, record_id)})
    one, *batched = maps
    assert any(t.entropy_sum > 0 for t in one.values())
    for other in batched:
        assert other.keys() == one.keys()
        for key, tile in one.items():
            assert other[key].cells == tile.cells and other[key].state_ids == tile.state_ids
            assert other[key].entropy_sum == pytest.approx(tile.entropy_sum, rel=1e-5, abs=1e-6)
            assert other[key].score == pytest.approx(tile.score, rel=1e-5, abs=1e-6)


def test_states_a_model_samples_nan_for_are_left_out_of_the_map(tmp_path: Path) -> None:
    """A model that samples NaN for some input (a fine-tuned tiny one did, on a world unlike its data) made the
    job fail on the database's refusal of a NaN score; now those states are left out and the rest is stored."""
    import torch

    from replay import where_next as store
    from service.runtime import open_runtime
    from service.where_next import compute_map
    from worldmodel.hvae import HierarchicalVAE
    from worldmodel.model import WorldModel
    from worldmodel.presets import PRESETS

    settings = _map_job_settings(tmp_path)
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS["tiny"]), "tiny-nan", torch.device("cpu"))
    with torch.no_grad():
        model.network.head.proj.bias.fill_(float("nan"))
    with open_runtime(settings) as rt:
        record = rt.buffer.register_log(hashlib.sha256(b"log").hexdigest(), "log.mcap", 1, split="train")
        rt.buffer.add(record.id, [_state(i, 6) for i in range(STATES)])
        summary = compute_map(settings, rt.factory, rt.buffer, model, "tiny-nan")
        assert summary.states == 3 and summary.tiles == 0
        stored = store.latest_map(rt.factory)
        assert stored is not None and stored.model_version == "tiny-nan"
