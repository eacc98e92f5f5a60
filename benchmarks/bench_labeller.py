"""Road labels for unlabelled drives: the learned road labeller against the geometric classifier, and what each
does to the world model trained on its labels.

Three sets of simulated drives, one drive per world style each, with disjoint seeds:
- A: labelled drives the labeller learns from;
- B: drives simulated twice from the same seed, with and without labels (same frames, same poses): the
  unlabelled copy is labelled by the geometric classifier and by the learned labeller, and every state is scored
  against the labelled copy's (the true road) on cells observed in both; the world model then trains on B
  labelled each of the three ways;
- C: labelled drives no model saw, where the three world models are scored (road IoU on cells unobserved in the
  past, mean of 8 samples, against the true road of x_full).
Poses come from the logs' ground truth, so the copies line up cell for cell. World styles the labeller never
saw: for each style, a labeller trained on A's drives of the other two styles is scored on B's drive of that one.

In full mode, when the real HDL-64 scans of ``../shared/data/kitti-hdl64-22`` are present, it also draws both
labellers' road over those scans to ``docs/road-labeller-real.png``.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from benchmarks.bench_quality import Split, evaluate, train_hvae
from perception.grid import Channel
from perception.ingest import IngestConfig, ingest_log
from perception.road_features import FeatureSpec
from worldmodel.recipe import DEFAULT_RECIPE
from worldmodel.road_labeller import training
from worldmodel.road_labeller.labeller import LearnedRoadLabeller

STYLES = ("grid", "suburban", "rural")
SEEDS = {"A": 300, "B": 400, "C": 500}
REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti-hdl64-22"
N = 8


def _simulate(folder: Path, group: str, duration_s: float, labels: bool = True) -> list[Path]:
    from sim.log import SimConfig, simulate_log

    paths = []
    for k, style in enumerate(STYLES):
        seed = SEEDS[group] + k
        path = folder / f"{group}-{style}-{seed}{'' if labels else '-unlabelled'}.mcap"
        simulate_log(path, SimConfig(seed=seed, world=style, duration_s=duration_s, labels=labels))
        paths.append(path)
    return paths


def _states(path: Path, config: IngestConfig) -> tuple[NDArray[np.float32], NDArray[np.float32], str]:
    past, full, source = [], [], ""
    with ingest_log(path, config) as run:
        for s in run:
            past.append(s.x_past)
            full.append(s.x_full)
        source = run.report.labels
    return np.stack(past), np.stack(full), source


def _bev_scores(pred: NDArray[np.float32], true: NDArray[np.float32]) -> dict[str, float]:
    """Road (> 0.5) of ``pred`` states against ``true`` ones on cells observed in both."""
    both = (pred[:, Channel.OBSERVED] > 0.5) & (true[:, Channel.OBSERVED] > 0.5)
    p = pred[:, Channel.ROAD][both] > 0.5
    t = true[:, Channel.ROAD][both] > 0.5
    tp, fp, fn = np.sum(p & t), np.sum(p & ~t), np.sum(~p & t)
    return {
        "precision": 100.0 * tp / max(tp + fp, 1),
        "recall": 100.0 * tp / max(tp + fn, 1),
        "iou": 100.0 * tp / max(tp + fp + fn, 1),
        "road_share": 100.0 * float(p.mean()),
        "true_share": 100.0 * float(t.mean()),
    }


@dataclass(frozen=True)
class _Budget:
    """How long the drives are and how long each model trains: the quick mode's or the full one's."""

    duration_s: float
    labeller_steps: int
    hvae_steps: int
    max_val: int  # C's states the world models are scored on, at the most

    @classmethod
    def of(cls, quick: bool) -> _Budget:
        return cls(20.0, 200, 150, 24) if quick else cls(40.0, 400, 500, 96)


@dataclass(frozen=True)
class _Drives:
    """The three sets of drives, one per world style each (the module's docstring says what each is for)."""

    a: list[Path]
    b_labelled: list[Path]
    b_unlabelled: list[Path]
    c: list[Path]

    @classmethod
    def simulate(cls, folder: Path, duration_s: float) -> _Drives:
        start = time.perf_counter()
        a = _simulate(folder, "A", duration_s)
        b_lab, b_unl = _simulate(folder, "B", duration_s), _simulate(folder, "B", duration_s, labels=False)
        c = _simulate(folder, "C", duration_s)
        print(f"simulated 12 drives in {time.perf_counter() - start:.0f} s")
        return cls(a, b_lab, b_unl, c)


# Per label source ("labels", "geometric", "learned"): B's x_past and x_full states, one array a drive.
_Datasets = dict[str, tuple[list[NDArray[np.float32]], list[NDArray[np.float32]]]]


def main(quick: bool) -> None:
    budget = _Budget.of(quick)
    torch.manual_seed(0)
    config = IngestConfig(
        grid=DEFAULT_RECIPE.geometry.grid,
        past_m=DEFAULT_RECIPE.geometry.past_m,
        future_m=DEFAULT_RECIPE.geometry.future_m,
        odometry="log",
    )
    print(
        f"drives: {budget.duration_s:.0f} s each, 32 beams, styles {', '.join(STYLES)}; "
        f"geometry {DEFAULT_RECIPE.geometry}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        drives = _Drives.simulate(folder, budget.duration_s)
        labeller, a_cells, b_cells = _labeller_on_sweeps(drives, budget.labeller_steps)
        _held_out_styles(a_cells, b_cells, budget.labeller_steps)
        datasets = _bev_states(drives, config, labeller)
        _world_models(datasets, drives.c, config, folder, budget)

    if not quick and REAL_DATA.is_dir():
        out = Path(__file__).resolve().parents[1] / "docs" / "road-labeller-real.png"
        draw_real(labeller, out)
        print(f"real HDL-64 scans: {out}")


def _labeller_on_sweeps(
    drives: _Drives, steps: int
) -> tuple[LearnedRoadLabeller, list[training.LabelledCells], list[training.LabelledCells]]:
    """1. The labeller on A, scored per sweep cell on B's labelled copy (held out: seeds it never saw)."""
    start = time.perf_counter()
    a_cells = [training.collect_cells(p, every=4) for p in drives.a]
    b_cells = [training.collect_cells(p, every=4) for p in drives.b_labelled]
    train, held = training.LabelledCells.concat(a_cells), training.LabelledCells.concat(b_cells)
    net = training.train_road_net(train, training.LabellerTrainConfig(steps=steps))
    labeller = LearnedRoadLabeller(net, FeatureSpec(), version="bench")
    print(f"labeller: {len(train)} sweeps, {steps} steps in {time.perf_counter() - start:.0f} s")
    learned_cells = training.score_cells(training.predict(net, held), held.target, held.mask)
    geo_cells = training.geometric_scores(held)
    print("sweep cells of B (0.5 m, within 40 m), against the labels:")
    for name, sc in (("geometric", geo_cells), ("learned", learned_cells)):
        print(
            f"  {name:9s} precision {sc.precision:5.1f}  recall {sc.recall:5.1f}  IoU {sc.iou:5.1f}  "
            f"road share {sc.road_share:4.1f} % (true {sc.true_road_share:4.1f} %)"
        )
    print(
        f"per sweep, this process ({torch.get_num_threads()} torch threads): {_speed(labeller, drives.b_unlabelled[0])}"
    )
    return labeller, a_cells, b_cells


def _held_out_styles(a_cells: list[training.LabelledCells], b_cells: list[training.LabelledCells], steps: int) -> None:
    """1b. World styles it never saw: trained on A's drives of the other two styles, scored on B's of this one."""
    print(f"held-out world styles (trained on A's other two styles, {steps} steps; sweep cells of B):")
    for k, style in enumerate(STYLES):
        rest = training.LabelledCells.concat([c for j, c in enumerate(a_cells) if j != k])
        held_style = b_cells[k]
        style_net = training.train_road_net(rest, training.LabellerTrainConfig(steps=steps))
        sc = training.score_cells(training.predict(style_net, held_style), held_style.target, held_style.mask)
        geo = training.geometric_scores(held_style)
        print(
            f"  {style:9s} learned P/R/IoU {sc.precision:5.1f} {sc.recall:5.1f} {sc.iou:5.1f}   "
            f"geometric {geo.precision:5.1f} {geo.recall:5.1f} {geo.iou:5.1f}   (target: learned IoU >= 70)"
        )


def _bev_states(drives: _Drives, config: IngestConfig, labeller: LearnedRoadLabeller) -> _Datasets:
    """2. BEV states of B's unlabelled copy, labelled each way, against the labelled copy's states."""
    start = time.perf_counter()
    datasets: _Datasets = {k: ([], []) for k in ("labels", "geometric", "learned")}
    print("BEV x_full road of B, cells observed in both copies, against the true labels:")
    print(f"  {'drive':16s} {'labeller':9s} {'precision':>9s} {'recall':>7s} {'IoU':>6s} {'road %':>7s} {'true %':>7s}")
    ratio = []
    for lab, unl in zip(drives.b_labelled, drives.b_unlabelled, strict=True):
        t0 = time.perf_counter()
        truth_past, truth_full, _ = _states(lab, config)
        datasets["labels"][0].append(truth_past)
        datasets["labels"][1].append(truth_full)
        t1 = time.perf_counter()
        for name, cfg in (("geometric", config), ("learned", replace(config, road_labeller=labeller))):
            t2 = time.perf_counter()
            past, full, source = _states(unl, cfg)
            if name == "learned":
                ratio.append((time.perf_counter() - t2) / (t1 - t0))
            assert source == name, (source, name)
            datasets[name][0].append(past)
            datasets[name][1].append(full)
            sc = _bev_scores(full, truth_full)
            print(
                f"  {unl.stem[2:18]:16s} {name:9s} {sc['precision']:9.1f} {sc['recall']:7.1f} {sc['iou']:6.1f} "
                f"{sc['road_share']:7.1f} {sc['true_share']:7.1f}"
            )
    for name in ("geometric", "learned"):
        sc = _bev_scores(np.concatenate(datasets[name][1]), np.concatenate(datasets["labels"][1]))
        print(f"  {'all of B':16s} {name:9s} {sc['precision']:9.1f} {sc['recall']:7.1f} {sc['iou']:6.1f}")
    print(
        f"ingestion time with the learned labeller / with the log's labels: {np.mean(ratio):.2f}x "
        f"({time.perf_counter() - start:.0f} s for the BEV part)"
    )
    return datasets


def _world_models(datasets: _Datasets, c: list[Path], config: IngestConfig, folder: Path, budget: _Budget) -> None:
    """3. The world model trained on B labelled each way, scored on C's true road."""
    val_past, val_full, _ = zip(*(_states(p, config) for p in c), strict=True)
    vp, vf = np.concatenate(val_past), np.concatenate(val_full)
    keep = np.linspace(0, len(vp) - 1, min(budget.max_val, len(vp))).round().astype(int)
    val = Split(vp[keep], vf[keep], vf[keep, Channel.ROAD])
    results = {}
    for name, (pasts, fulls) in datasets.items():
        split = Split(np.concatenate(pasts), np.concatenate(fulls), np.zeros(0, np.float32))
        model, seconds = train_hvae(DEFAULT_RECIPE, split, folder / f"hvae-{name}", budget.hvae_steps)
        table = evaluate(lambda s, i, m=model: m.sample(s, N, seed=i), val, deterministic=False)
        results[name] = (table.value("mean_unobserved", N), table.value("best_unobserved", N), seconds)
    print(f"world model ({DEFAULT_RECIPE.preset}, {budget.hvae_steps} steps on B) scored on C ({len(keep)} states):")
    for name, (mean8, best8, seconds) in results.items():
        print(
            f"  trained on {name:9s} labels: unobserved mean-of-{N} {mean8:5.1f}, best-of-{N} {best8:5.1f} "
            f"({seconds:.0f} s)"
        )
    gap = results["labels"][0] - results["learned"][0]
    print(
        f"checks: learned labeller BEV IoU vs geometric; world model gap to true labels {gap:.1f} points (target <= 10)"
    )


def _speed(labeller: LearnedRoadLabeller, log: Path, n: int = 30) -> str:
    """The labeller's time per sweep against KISS-ICP's on the same sweeps, interleaved (this box is noisy)."""
    from perception.odometry import make_odometry
    from perception.reader import Frame
    from perception.sweeps import localised_sweeps

    sweeps = [s for _, s in zip(range(n), localised_sweeps(log, "log"), strict=False)]
    icp = make_odometry("kiss-icp", 100.0, 2.0, None, False, 0)
    t_label = t_icp = 0.0
    for s in sweeps:
        t0 = time.perf_counter()
        labeller.classify(s.points, s.intensity, s.path_xy)
        t1 = time.perf_counter()
        icp.pose(Frame(s.index, 0, s.points, s.intensity, None, None))
        t_label, t_icp = t_label + t1 - t0, t_icp + time.perf_counter() - t1
    k = max(len(sweeps), 1)
    return (
        f"learned labeller {1e3 * t_label / k:.0f} ms, KISS-ICP {1e3 * t_icp / k:.0f} ms "
        f"(labeller / KISS-ICP = {t_label / max(t_icp, 1e-9):.2f}x, {len(sweeps)} sweeps)"
    )


def draw_real(labeller: LearnedRoadLabeller, out: Path) -> None:
    """Both labellers over the 22 real scans, accumulated with KISS-ICP: geometric left, learned right."""
    from perception.convert import convert_folder
    from perception.ground import classify_geometric
    from perception.labels import PointClass
    from perception.render import side_by_side
    from perception.sweeps import localised_sweeps

    cell, half = 0.2, 150  # 60 m square around the middle of the drive
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "real.mcap"
        convert_folder(REAL_DATA, log, "pcd")
        sweeps = list(localised_sweeps(log, "kiss-icp"))
    centre = sweeps[len(sweeps) // 2].pose
    inverse = np.linalg.inv(centre)
    counts = {k: np.zeros((2 * half, 2 * half)) for k in ("seen", "geometric", "learned")}
    for sweep in sweeps:
        local = (inverse @ sweep.pose)[:3]
        xyz = sweep.points @ local[:, :3].T + local[:, 3]
        r = np.floor(-xyz[:, 0] / cell).astype(int) + half  # forward is up
        col = np.floor(-xyz[:, 1] / cell).astype(int) + half  # left is left
        inside = (r >= 0) & (r < 2 * half) & (col >= 0) & (col < 2 * half)
        np.add.at(counts["seen"], (r[inside], col[inside]), 1)
        geo, _ = classify_geometric(sweep.points, sweep.intensity)
        learned, _ = labeller.classify(sweep.points, sweep.intensity, sweep.path_xy)
        for name, classes in (("geometric", geo), ("learned", learned)):
            road = inside & (classes == PointClass.ROAD)
            np.add.at(counts[name], (r[road], col[road]), 1)
    seen = counts["seen"] > 0
    panels = []
    for name in ("geometric", "learned"):
        rgb = np.full((2 * half, 2 * half, 3), 25, dtype=np.float64)
        rgb[seen] = 90
        road = counts[name] > 0.5 * np.maximum(counts["seen"], 1)
        rgb[road] = (60, 200, 90)
        rgb[half - 2 : half + 2, half - 2 : half + 2] = (230, 30, 30)
        panels.append(np.clip(rgb, 0, 255).astype(np.uint8).repeat(2, axis=0).repeat(2, axis=1))
    from PIL import Image, ImageDraw

    image = Image.fromarray(side_by_side(panels, gap=8))
    draw = ImageDraw.Draw(image)
    width = panels[0].shape[1]
    for k, caption in enumerate(("geometric classifier: road (green)", "learned road labeller: road (green)")):
        draw.text((k * (width + 8) + 8, 8), caption, fill=(255, 255, 255))
    draw.text(
        (8, image.height - 18),
        "22 real HDL-64 scans, KISS-ICP poses; grey: seen, red: car; forward is up, 60 m",
        fill=(255, 255, 255),
    )
    image.save(out)
