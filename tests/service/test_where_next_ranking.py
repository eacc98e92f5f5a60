"""The where-next ranking's two terms besides entropy: the mutual information between the samples
(``where_next.measure``) and the representativeness of each log (``where_next.density_weight``).

Real parts throughout: the map job (``service.where_next.compute_map``) with a tiny world model on a SQLite buffer.
Where a test needs every log equally uncertain, the model's output head is zeroed, so each of its samples says road
probability 0.5 in every cell whatever the input: the entropy of the mean is 1 bit everywhere and the samples agree
exactly (mutual information 0). An untrained model with seeded weights gives samples that differ with the latents.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from perception.sample import BevSample, SampleMeta
from perception.uncertainty_tiles import tile_score
from service.settings import Settings, load_settings
from service.settings_where_next import WhereNextSettings

GRID = 64
STATES = 3


def _state(name: str, i: int, intensity: tuple[float, float]) -> BevSample:
    """A straight road ahead, the half of the grid behind the ego seen, its left and right lanes at lidar
    ``intensity``."""
    full = np.zeros((N_CHANNELS, GRID, GRID), dtype=np.float32)
    full[Channel.ROAD] = 0.02
    full[Channel.ROAD, :, 28:36] = 0.98
    full[Channel.INTENSITY, :, 28:32], full[Channel.INTENSITY, :, 32:36] = intensity
    full[Channel.OBSERVED] = 1.0
    past = full.copy()
    hidden = slice(0, GRID // 2)
    past[Channel.ROAD, hidden] = UNSEEN_ROAD
    past[Channel.INTENSITY, hidden] = 0.0
    past[Channel.OBSERVED, hidden] = 0.0
    meta = SampleMeta(f"{name}.mcap", i, i * 10**8, (4.0 * i, 0.0, 0.0), "labels", "log")
    return BevSample(past, full, np.zeros((4, 3), dtype=np.float32), meta)


def _settings(data_dir: Path, **where_next: object) -> Settings:
    return load_settings(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'pwm.db'}",
        perception={"grid_size": GRID},
        worldmodel={"device": "cpu", "num_threads": 1},
        base_models={"enabled": False},
        scheduler={"enabled": False},
        where_next={"tile_m": 8.0, "states_per_log": STATES, "samples": 4, **where_next},
    )


def _model(flat: bool) -> object:
    """A tiny world model with seeded weights; ``flat``: its head zeroed (every sample 0.5 in every cell)."""
    import torch

    from worldmodel.hvae import HierarchicalVAE
    from worldmodel.model import WorldModel
    from worldmodel.presets import PRESETS

    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS["tiny"]), "tiny", torch.device("cpu"))
    if flat:
        with torch.no_grad():
            model.network.head.proj.weight.zero_()
            model.network.head.proj.bias.zero_()
    return model


def _fill(rt: object, logs: Sequence[tuple[str, tuple[float, float]]]) -> dict[str, int]:
    """Register each (name, road intensity) log with its states; their ids by name."""
    ids = {}
    for name, intensity in logs:
        record = rt.buffer.register_log(hashlib.sha256(name.encode()).hexdigest(), f"{name}.mcap", 1, split="train")  # type: ignore[attr-defined]
        rt.buffer.add(record.id, [_state(name, i, intensity) for i in range(STATES)])  # type: ignore[attr-defined]
        ids[name] = record.id
    return ids


# The outlier comes first: at equal scores every tie goes to the lowest log id, so only the density term can put it
# last. Half its road is bright (as the industrial worlds' is), the three typical logs' road dim: cosine 1 / sqrt(2)
# between it and each of them, so its density is 0.71 and theirs (1 + 1 + 0.71) / 3 = 0.90.
LOGS = (("outlier", (0.3, 0.9)), ("typical-a", (0.3, 0.3)), ("typical-b", (0.3, 0.3)), ("typical-c", (0.3, 0.3)))
OUTLIER_DENSITY, TYPICAL_DENSITY = 2**-0.5, (2 + 2**-0.5) / 3


def test_density_ranks_an_outlier_below_equally_uncertain_typical_logs_and_weight_0_changes_nothing(
    tmp_path: Path,
) -> None:
    from service.runtime import open_runtime
    from service.where_next import answer, compute_map, log_scores, ranking

    model = _model(flat=True)
    results = {}
    with open_runtime(_settings(tmp_path)) as rt:
        ids = _fill(rt, LOGS)
        for weight in (0.0, 2.0):
            settings = _settings(tmp_path, density_weight=weight)
            compute_map(settings, rt.factory, rt.buffer, model, f"w{weight}")  # type: ignore[arg-type]
            results[weight] = (
                ranking(rt.factory, 1000).places,
                ranking(rt.factory, 1000, tile_m=16.0).places,
                log_scores(rt.factory),
                answer(rt.factory, None, 3, None),
            )
    outlier = ids["outlier"]
    places, coarse, logs, api = results[0.0]
    # Every log is equally uncertain: 1 bit in every unobserved cell.
    assert all(s.uncertainty == pytest.approx(1.0, abs=1e-4) for s in logs)
    # Weight 0 is the ranking without the term: each score the plain visit-discounted mean, ties to the lowest id.
    assert all(p.score == tile_score(p.mean_entropy, p.visits, 10.0) for p in places)
    assert places[0].log_id == outlier and coarse[0].log_id == outlier and logs[0].log_id == outlier
    assert api.density_weight == 0.0 and api.measure == "entropy" and api.places[0].log_id == outlier
    # The densities are computed (and reported) either way.
    density = {s.log_id: s.density for s in logs}
    assert density == pytest.approx({i: OUTLIER_DENSITY if i == outlier else TYPICAL_DENSITY for i in ids.values()})

    places, coarse, logs, api = results[2.0]
    assert logs[-1].log_id == outlier and logs[0].log_id != outlier
    assert logs[-1].score == pytest.approx(logs[-1].uncertainty * density[outlier] ** 2)  # type: ignore[operator]
    # Every tile of the outlier now ranks below every tile of the typical logs, at the stored and a coarser size.
    for ranked in (places, coarse):
        order = [p.log_id for p in ranked]
        assert outlier in order and all(log_id == outlier for log_id in order[order.index(outlier) :]), order
    assert api.density_weight == 2.0 and api.places[0].log_id != outlier
    assert api.places[0].density == pytest.approx(density[api.places[0].log_id], abs=1e-6)


def test_mutual_information_is_0_where_the_samples_agree_and_positive_where_they_differ(tmp_path: Path) -> None:
    from service.runtime import open_runtime
    from service.where_next import compute_map, log_scores

    scores = {}
    with open_runtime(_settings(tmp_path)) as rt:
        _fill(rt, LOGS[1:2])
        for flat in (True, False):
            model = _model(flat)
            for measure in ("entropy", "mutual_information"):
                settings = _settings(tmp_path, measure=measure)
                compute_map(settings, rt.factory, rt.buffer, model, f"{flat}-{measure}")  # type: ignore[arg-type]
                (scored,) = log_scores(rt.factory)
                scores[flat, measure] = scored.uncertainty
    # Samples that agree on 0.5 everywhere: the entropy of their mean is 1 bit, but they do not disagree at all.
    assert scores[True, "entropy"] == pytest.approx(1.0, abs=1e-4)
    assert scores[True, "mutual_information"] == pytest.approx(0.0, abs=1e-5)
    # Samples that differ: some disagreement, never more than the entropy of their mean.
    assert 0.0 < scores[False, "mutual_information"] < scores[False, "entropy"]


@pytest.mark.parametrize(
    "bad",
    [
        {"density_weight": -0.5},
        {"density_weight": float("nan")},
        {"density_weight": float("inf")},
        {"density_weight": 11.0},
        {"density_weight": "a lot"},
        {"measure": "bald"},
    ],
)
def test_a_bad_ranking_setting_is_refused(bad: dict[str, object], monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValidationError):
        WhereNextSettings(**bad)  # type: ignore[arg-type]
    (key, value), *_ = bad.items()
    monkeypatch.setenv(f"PWM_WHERE_NEXT__{key.upper()}", str(value))
    with pytest.raises(ValidationError):
        load_settings()


def test_the_ranking_settings_default_to_entropy_alone() -> None:
    defaults = WhereNextSettings()
    assert defaults.measure == "entropy" and defaults.density_weight == 0.0
    assert WhereNextSettings(measure="mutual_information", density_weight=1.5).density_weight == 1.5
