"""``PseudoGroundTruth``: a trained stage 1 (structure + texture generator) that turns x_full into x_star.

This is what regeneration and the benchmarks use; it runs in eval mode, and the generator's noise (when it takes
any) is seeded from a hash of each sample, so the same version always writes the same x_star for the same x_full.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from perception.grid import N_CHANNELS
from worldmodel.device import resolve_device
from worldmodel.errors import CheckpointError, InvalidStateError
from worldmodel.pseudo_gt.checkpoint import Stage1Checkpoint, load_checkpoint, stage1_version
from worldmodel.pseudo_gt.compose import completed_structure, compose_x_star
from worldmodel.pseudo_gt.config import Stage1Config
from worldmodel.pseudo_gt.structure import StructureModel
from worldmodel.pseudo_gt.targets import check_states
from worldmodel.pseudo_gt.texture import TextureGenerator, seeded_noise


class PseudoGroundTruth:
    """Fills x_full with a plausible structure and texture. Build with :meth:`load` or from trained modules."""

    def __init__(
        self,
        config: Stage1Config,
        structure: StructureModel,
        texture: TextureGenerator,
        version: str | None = None,
        path: Path | None = None,
        mode: int | None = None,
        device: str = "cpu",
    ) -> None:
        self.config = config
        self.device = resolve_device(device)
        self.structure = structure.to(self.device).eval()
        self.texture = texture.to(self.device).eval()
        self.version = version or stage1_version(config, structure.state_dict(), texture.state_dict())
        self.path = path
        self.mode = structure.default_mode() if mode is None else mode

    @property
    def grid_size(self) -> int:
        return self.config.structure.grid_size

    @classmethod
    def from_checkpoint(
        cls, ckpt: Stage1Checkpoint, path: Path | None = None, device: str = "cpu"
    ) -> PseudoGroundTruth:
        structure = StructureModel(ckpt.config.structure)
        texture = TextureGenerator(ckpt.config.texture)
        try:
            structure.load_state_dict(ckpt.structure)
            texture.load_state_dict(ckpt.texture)
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"stage-1 weights do not match their config: {exc}") from exc
        return cls(ckpt.config, structure, texture, version=ckpt.state.get("version"), path=path, device=device)

    @classmethod
    def load(cls, folder: Path, device: str = "cpu") -> PseudoGroundTruth:
        """Load a checkpoint folder written by stage-1 training (verifies the version hash)."""
        return cls.from_checkpoint(load_checkpoint(Path(folder)), path=Path(folder), device=device)

    @torch.no_grad()
    def predict(
        self, x_full: NDArray[np.float32], batch_size: int = 16
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Road probability and inpainted intensity, each ``(B, H, W)``, for ``(B, 6, H, W)`` states."""
        roads, textures = [], []
        for start in range(0, len(x_full), batch_size):
            states = torch.as_tensor(np.ascontiguousarray(x_full[start : start + batch_size]), device=self.device)
            prob = self.structure.predict(states, mode=self.mode)
            inputs = completed_structure(states, prob)
            if self.config.texture.noise_channels:
                seeds = [zlib.crc32(state.tobytes()) for state in x_full[start : start + batch_size]]
                inputs = seeded_noise(inputs, self.config.texture.noise_channels, seeds)
            roads.append(prob.cpu().numpy())
            textures.append(self.texture(inputs).cpu().numpy())
        return np.concatenate(roads).astype(np.float32), np.concatenate(textures).astype(np.float32)

    def fill(self, x_full: NDArray[np.float32], batch_size: int = 16) -> NDArray[np.float32]:
        """x_star for one ``(6, H, W)`` state or a ``(B, 6, H, W)`` batch (same shape back, float32)."""
        states = np.asarray(x_full, dtype=np.float32)
        single = states.ndim == 3
        if single:
            states = states[None]
        if states.ndim != 4 or states.shape[1] != N_CHANNELS:
            raise InvalidStateError(f"x_full must be (6, H, W) or (B, 6, H, W), got {np.shape(x_full)}")
        check_states(torch.from_numpy(states), self.grid_size, "x_full")
        if len(states) == 0:
            return states.copy()
        structure_prob, texture = self.predict(states, batch_size)
        x_star = compose_x_star(states, structure_prob, texture)
        return x_star[0] if single else x_star
