"""Road-labeller checkpoints: ``<root>/<version>/`` with ``weights.safetensors``, ``config.json`` (net, feature
grid, feature names, decision threshold) and ``state.json`` (training steps, held-out metrics, the logs it learned
from). The version hashes config and weights, so the same weights always carry the same version and a swapped or
torn file is caught on load. Writing and reading the folder is ``worldmodel.checkpoint_folder``'s."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from torch import Tensor

from perception.road_features import FEATURES, FeatureSpec
from worldmodel.checkpoint_folder import new_checkpoint_folder, read_json, read_tensors, write_json, write_tensors
from worldmodel.errors import CheckpointError
from worldmodel.road_labeller.network import RoadNetConfig

FORMAT = "pwm-road-labeller/1"


@dataclass
class LabellerCheckpoint:
    net: RoadNetConfig
    spec: FeatureSpec
    weights: dict[str, Tensor]
    threshold: float = 0.5
    state: dict[str, Any] = field(default_factory=dict)

    def config_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "net": self.net.to_json(),
            "spec": asdict(self.spec),
            "features": list(FEATURES),
            "threshold": self.threshold,
        }


def labeller_version(config: dict[str, Any], weights: dict[str, Tensor]) -> str:
    digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
    for name in sorted(weights):
        tensor = weights[name].detach().cpu().contiguous()
        digest.update(name.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.numpy().tobytes())
    return f"rl-{digest.hexdigest()[:12]}"


def save_labeller(root: Path, ckpt: LabellerCheckpoint) -> tuple[str, Path]:
    """Write ``ckpt`` under ``root/<version>`` atomically; (version, folder). The same weights again: a no-op."""
    config = ckpt.config_json()
    weights = {k: v.detach().cpu().contiguous() for k, v in ckpt.weights.items()}
    version = labeller_version(config, weights)
    final = root / version
    if final.exists():
        return version, final
    with new_checkpoint_folder(final) as tmp:
        write_json(tmp / "config.json", config)
        write_tensors(tmp / "weights.safetensors", weights)
        write_json(tmp / "state.json", {**ckpt.state, "version": version})
    return version, final


def load_labeller_checkpoint(folder: Path) -> LabellerCheckpoint:
    """Read and verify a checkpoint folder; :class:`CheckpointError` for anything missing, foreign or torn."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"no road-labeller checkpoint at {folder}")
    config = read_json(folder / "config.json")
    if config.get("format") != FORMAT:
        raise CheckpointError(f"{folder} is not a {FORMAT} checkpoint")
    if list(config.get("features", [])) != list(FEATURES):
        raise CheckpointError(f"{folder} was trained on other features than this code computes ({FEATURES})")
    try:
        net = RoadNetConfig.from_json(config["net"])
        spec = FeatureSpec(**config["spec"])
        threshold = float(config["threshold"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder} has an invalid config: {exc}") from None
    weights = read_tensors(folder / "weights.safetensors")
    state = read_json(folder / "state.json")
    version = labeller_version(config, weights)
    if state.get("version") != version:
        raise CheckpointError(f"{folder} claims version {state.get('version')!r}, its weights hash to {version}")
    return LabellerCheckpoint(net, spec, weights, threshold, state)
