"""Stage 1 of the method: pseudo ground truth x_star from x_full (structure model, texture GAN, composition).

Needs the future, so it only serves training: the world model learns from x_star instead of the holes of x_full.
"""

from worldmodel.pseudo_gt.checkpoint import Stage1Checkpoint, latest_checkpoint, load_checkpoint, stage1_version
from worldmodel.pseudo_gt.compose import completed_structure, compose_x_star
from worldmodel.pseudo_gt.config import Stage1Config, StructureConfig, TextureConfig, TrainConfig
from worldmodel.pseudo_gt.facade import PseudoGroundTruth
from worldmodel.pseudo_gt.structure import StructureModel, winner_takes_all_kl
from worldmodel.pseudo_gt.targets import road_target, structure_loss
from worldmodel.pseudo_gt.texture import CellDiscriminator, TextureGenerator
from worldmodel.pseudo_gt.training import Stage1Batch, Stage1Result, Stage1Source, Stage1Trainer, train_stage1

__all__ = [
    "CellDiscriminator",
    "PseudoGroundTruth",
    "Stage1Batch",
    "Stage1Checkpoint",
    "Stage1Config",
    "Stage1Result",
    "Stage1Source",
    "Stage1Trainer",
    "StructureConfig",
    "StructureModel",
    "TextureConfig",
    "TextureGenerator",
    "TrainConfig",
    "completed_structure",
    "compose_x_star",
    "latest_checkpoint",
    "load_checkpoint",
    "road_target",
    "stage1_version",
    "structure_loss",
    "train_stage1",
    "winner_takes_all_kl",
]
