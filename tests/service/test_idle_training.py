"""Idle training and the best-model gate with real tiny models: rounds without new data improve the promoted model
until a plateau, and a candidate worse than the best promoted model is never promoted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from api.app import create_app
from perception.grid import N_CHANNELS, Channel
from perception.sample import BevSample, SampleMeta
from replay.buffer import BufferConfig, ReplayBuffer
from service.assembly import build_worker
from service.continual import ReplayMixSource, promotion_gate
from service.registry import WORLD_MODEL
from service.runtime import Runtime
from service.scheduler import ContinualPolicy, idle_verdict
from service.settings import Settings
from tests.replay.helpers import fake_sha, make_sample
from tests.service.conftest import loop_settings
from worldmodel.checkpoint import load_tensors, read_checkpoint, write_checkpoint
from worldmodel.train import TrainConfig, train_world_model


def test_idle_verdict_goes_on_while_the_window_gains_and_stops_at_the_plateau() -> None:
    assert idle_verdict([], 3, 0.5).train
    assert idle_verdict([0.0, 0.0], 3, 0.5).train  # too few rounds to judge
    going = idle_verdict([4.0, 0.1, 0.3, 0.2], 3, 0.5)
    assert going.train and going.reason == "idle round 5: improving (+0.6 IoU over the last 3 rounds)"
    stopped = idle_verdict([4.0, 0.1, 0.2, 0.1], 3, 0.5)
    assert not stopped.train
    assert stopped.reason == "plateau: +0.4 IoU over the last 3 rounds (needs +0.5); waiting for new data"


def test_gate_compares_with_the_best_promoted_model_not_the_current_one() -> None:
    best = {"mean_unobserved@8": 40.0, "mean_all@8": 70.0}
    current = {"mean_unobserved@8": 39.2, "mean_all@8": 69.5}  # promoted within the margin of the best
    drifting = {"mean_unobserved@8": 38.5, "mean_all@8": 69.0}  # within the margin of the current one
    assert promotion_gate(drifting, current, 1.0).promote
    verdict = promotion_gate(drifting, best, 1.0)
    assert not verdict.promote and "mean_unobserved@8 38.50 < 40.00" in verdict.reason


def _settings(data_dir: Path, url: str, **scheduler: object) -> Settings:
    scheduler = {"promotion_margin": 0.01, "eval_max_states": 4, **scheduler}
    return loop_settings(data_dir, url, scheduler=scheduler)


def _wide_road(seed: int, frame: int, size: int = 64) -> BevSample:
    """A state a tiny model learns within a few steps: road right of a column, the near rows unseen in x_past."""
    rng = np.random.default_rng(seed)
    full = np.zeros((N_CHANNELS, size, size), dtype=np.float32)
    full[Channel.ROAD] = 0.05
    full[Channel.ROAD, :, int(rng.integers(size // 4, size // 2)) :] = 0.95
    full[Channel.INTENSITY] = rng.random((size, size), dtype=np.float32)
    full[Channel.OBSERVED] = 1.0
    past = full.copy()
    cut = int(rng.integers(size // 4, size // 2))
    past[Channel.OBSERVED, :cut], past[Channel.ROAD, :cut], past[Channel.INTENSITY, :cut] = 0.0, 0.5, 0.0
    trajectory = np.cumsum(rng.normal(size=(20, 3)), axis=0).astype(np.float32)
    meta = SampleMeta("wide.mcap", frame, 1_000_000 * frame, (float(frame), 0.0, 0.0), "labels", "kiss-icp")
    return BevSample(past, full, trajectory, meta)


def _fill(rt: Runtime, train: int = 24, val: int = 6, first_seed: int = 0) -> None:
    """Real BEV samples in one training and (optionally) one validation log."""
    buffer = rt.buffer
    train_log = buffer.register_log(fake_sha(f"train-{first_seed}"), f"train-{first_seed}.mcap", 1, split="train")
    buffer.add(train_log.id, [_wide_road(first_seed + i, frame=i) for i in range(train)])
    if val:
        val_log = buffer.register_log(fake_sha(f"val-{first_seed}"), f"val-{first_seed}.mcap", 1, split="val")
        buffer.add(val_log.id, [_wide_road(10_000 + first_seed + i, frame=i) for i in range(val)])


def _train(rt: Runtime, steps: int, out: Path) -> tuple[str, Path]:
    source = ReplayMixSource(rt.buffer, [], new_fraction=0.0, seed=1)
    config = TrainConfig(preset="tiny", steps=steps, batch_size=4, lr=5e-3, warmup_steps=5, num_threads=1, ema_rate=0.9)
    result = train_world_model(source, config, out)
    assert result.version is not None and result.checkpoint is not None
    return result.version, result.checkpoint


def _damaged(checkpoint: Path, out: Path, seed: int) -> tuple[str, Path]:
    """The same weights with heavy noise on every tensor and an output head that ignores its features and says "no
    road" everywhere: a valid checkpoint of a broken model. (Noise alone once broke it by sampling inf and NaN,
    which read as no road; with a draw's scale capped, a noised model's bounded garbage can call everything road,
    which on these wide-road states beats a 20-step model.)"""
    loaded = read_checkpoint(checkpoint)
    gen = torch.Generator().manual_seed(seed)
    weights = {
        k: v + 3.0 * (v.float().std() + 1e-2) * torch.randn(v.shape, generator=gen) if v.is_floating_point() else v
        for k, v in load_tensors(checkpoint, "ema.safetensors").items()
    }
    weights["head.proj.weight"] = torch.zeros_like(weights["head.proj.weight"])  # the head ignores its features
    weights["head.proj.bias"] = torch.full_like(weights["head.proj.bias"], -20.0)  # road probability ~2e-9
    params = [torch.nn.Parameter(v.clone()) for v in weights.values() if v.is_floating_point()]
    info = write_checkpoint(
        out,
        step=loaded.step + 1,
        model_config=loaded.model,
        train_config=loaded.train,
        model_state=weights,
        ema_state=weights,
        optimizer=torch.optim.AdamW(params),
        state={"parent": loaded.version},
    )
    return info.version, info.path


def _evaluate(rt: Runtime, settings: Settings, version: str) -> dict[str, object]:
    worker, wrt = build_worker(settings, name="evaluator", policy=False)
    try:
        job = rt.queue.enqueue("evaluate", {"version": version})
        worker.run(until_idle=True)
        done = rt.queue.get(job.id)
        assert done.status == "done", done.error
        return dict(done.result)
    finally:
        wrt.close()


def test_a_damaged_candidate_is_never_promoted_even_over_a_worse_current_model(data_dir: Path, sqlite_url: str) -> None:
    settings = _settings(data_dir, sqlite_url, enabled=False)
    worker, rt = build_worker(settings, policy=False)
    try:
        _fill(rt)
        good, good_path = _train(rt, 20, data_dir / "good")
        rt.registry.register(WORLD_MODEL, good, good_path, "tiny")  # the first one is promoted at once
        first = _evaluate(rt, settings, good)
        assert first["outcome"] == "already current"

        # A damaged candidate against the trained model: rejected.
        broken, broken_path = _damaged(good_path, data_dir / "broken", seed=1)
        rt.registry.register(WORLD_MODEL, broken, broken_path, "tiny", parent=good)
        verdict = _evaluate(rt, settings, broken)
        assert verdict["outcome"] == "rejected", verdict
        assert verdict["best"] == {"version": good, "gate": first["gate"]}  # re-scored on the same noise
        assert rt.registry.get(broken).status == "rejected"

        # Someone promotes a damaged model by hand (or many small slips added up): the next damaged candidate is
        # about as good as the current model, but the gate holds it against the best promoted one.
        slipped, slipped_path = _damaged(good_path, data_dir / "slipped", seed=2)
        rt.registry.register(WORLD_MODEL, slipped, slipped_path, "tiny", parent=good)
        rt.registry.promote(slipped)
        again, again_path = _damaged(good_path, data_dir / "again", seed=3)
        rt.registry.register(WORLD_MODEL, again, again_path, "tiny", parent=slipped)
        verdict = _evaluate(rt, settings, again)
        assert verdict["outcome"] == "rejected", verdict
        best = verdict["best"]
        assert isinstance(best, dict) and best["version"] == good and good in str(verdict["reason"])
        assert rt.registry.current(WORLD_MODEL).version == slipped  # type: ignore[union-attr]
        gate, good_gate = verdict["gate"], first["gate"]
        assert isinstance(gate, dict) and isinstance(good_gate, dict)
        key = next(k for k in gate if k.startswith("mean_unobserved@"))
        assert gate[key] < good_gate[key] - 1.0
    finally:
        rt.close()


def _rounds(rt: Runtime) -> list[tuple[int, bool, str]]:
    """(round, idle, outcome) of every evaluated round, oldest first."""
    out = []
    for job in rt.queue.recent(kind="evaluate", status="done", newest_first=False, limit=500):
        out.append((int(job.payload["round"]), bool(job.payload.get("idle")), str(job.result["outcome"])))
    return out


# About 90 s on the shared 2-core box, most of it the two data rounds' stage 1 (its holdout mode scoring); the
# idle rounds themselves take about 2 s each.
@pytest.mark.timeout(300)
def test_idle_rounds_improve_until_a_plateau_then_new_data_restarts_them(data_dir: Path, sqlite_url: str) -> None:
    settings = _settings(
        data_dir,
        sqlite_url,
        idle_training=True,
        plateau_rounds=2,
        plateau_min_gain=2.0,
        steps_per_round=4,
        bootstrap_steps=40,
    )
    worker, rt = build_worker(settings, name="w1")
    policy = ContinualPolicy(rt.factory, rt.queue, settings.scheduler)
    try:
        _fill(rt)
        assert policy.decide().reason.startswith("24 new samples")
        worker.run(until_idle=True, max_jobs=80)
        rounds = _rounds(rt)
        assert rounds[0][:2] == (1, False) and all(idle for _, idle, _ in rounds[1:])
        gains = policy.idle_gains()
        assert len(gains) == len(rounds) - 1 >= 2
        # It stopped exactly when the rule says: every earlier window gained enough, the last one did not.
        for end in range(2, len(gains)):
            assert sum(gains[end - 2 : end]) >= 2.0, gains
        assert sum(gains[-2:]) < 2.0, gains
        decision = policy.decide()
        assert not decision.start and decision.reason.startswith("plateau: ")
        assert decision.reason.endswith("over the last 2 rounds (needs +2.0); waiting for new data")
        assert policy.tick() is None
        with TestClient(create_app(settings)) as client:  # the API shows the same reason
            shown = client.get("/v1/training").json()["policy"]
        assert shown == {"start": False, "idle": False, "reason": decision.reason, "new_samples": 0}
        # Idle rounds resumed from the promoted model on replay alone, and never lowered the best model.
        tunes = rt.queue.recent(kind="fine-tune", newest_first=False, limit=500)
        assert all(t.result["train"]["new_samples"] == 0 for t in tunes[1:])
        assert all(t.payload["until_seq"] == tunes[0].payload["until_seq"] for t in tunes[1:])
        assert all(g >= 0.0 for g in gains)

        # New data: a data round (stage 1 included), then idle rounds again from a fresh count.
        _fill(rt, train=8, val=0, first_seed=500)
        assert policy.decide().reason.startswith("8 new samples")
        worker.run(max_jobs=3)  # pseudo-gt, fine-tune, evaluate
        assert [r[:2] for r in _rounds(rt)[len(rounds) :]] == [(len(rounds) + 1, False)]
        assert policy.idle_gains() == []
        restart = policy.decide()
        assert restart.start and restart.idle and restart.reason.startswith("idle round 1: improving")
    finally:
        rt.close()


def test_prioritized_replay_weights_reach_the_loss(data_dir: Path, sqlite_url: str, tmp_path: Path) -> None:
    with ReplayBuffer(sqlite_url, data_dir / "blobs", BufferConfig(val_fraction=0.0)) as buffer:
        log_id = buffer.register_log(fake_sha("p"), "p.mcap", 1).id
        ids = buffer.add(log_id, [make_sample(i, frame=i) for i in range(8)])
        buffer.update_priorities(ids, [10.0] + [0.1] * 7)  # one sample ~100x likelier than the others
        source = ReplayMixSource(buffer, [], new_fraction=0.0, strategy="prioritized", beta_start=0.4, anneal_steps=5)
        source.prepare(0, 1, 0)
        assert source.priority_beta() == pytest.approx(0.4)
        first = source.next_batch(16)
        assert first.weights is not None and first.weights.shape == (16,)
        heavy = np.array([i == ids[0] for i in first.ids])
        # (n P(i))^-beta / max: the likely sample weighs (p_low / p_high)^beta, the rare ones 1.
        p_high, p_low = ((loss + buffer.config.priority_eps) ** buffer.config.priority_alpha for loss in (10.0, 0.1))
        assert heavy.any() and (~heavy).any()
        assert np.allclose(first.weights[~heavy], 1.0)
        assert np.allclose(first.weights[heavy], (p_low / p_high) ** 0.4, rtol=1e-4)
        for _ in range(3):
            source.next_batch(16)
        assert source.priority_beta() == pytest.approx(1.0)  # annealed to full correction at the last step
        last = source.next_batch(16)
        assert last.weights is not None
        assert np.allclose(last.weights[[i == ids[0] for i in last.ids]], p_low / p_high, rtol=1e-4)

        # A zero weight removes a sample from the update: changing its content changes nothing trained.
        batch = buffer.get(ids[:2])

        def train_on(second: np.ndarray, weights: list[float], out: str) -> dict[str, torch.Tensor]:
            class Fixed:
                def next_batch(self, batch_size: int):  # type: ignore[no-untyped-def]
                    from worldmodel.train import TrainBatch

                    past = np.stack([batch.x_past[0], second])
                    target = np.stack([batch.x_target[0], second])
                    return TrainBatch(ids=ids[:2], x_past=past, x_target=target, weights=np.array(weights, np.float32))

            config = TrainConfig(preset="tiny", steps=2, batch_size=2, warmup_steps=0, num_threads=1, ema_rate=0.0)
            result = train_world_model(Fixed(), config, tmp_path / out)
            assert result.checkpoint is not None
            return load_tensors(result.checkpoint, "model.safetensors")

        other = make_sample(99, frame=99).x_past
        a = train_on(batch.x_past[1], [1.0, 0.0], "a")
        b = train_on(other, [1.0, 0.0], "b")
        c = train_on(other, [1.0, 1.0], "c")
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert any(not torch.equal(a[k], c[k]) for k in a)
