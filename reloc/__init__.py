"""Relocalization: the 4-channel PoseNet, its training, the particle filter and the evaluation.

Public API (each name lives in the module given, and is imported from it on first use)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fusionloc.exports import lazy_exports

if TYPE_CHECKING:
    from fusionloc.reloc.evaluate import Evaluation, evaluate_sequence
    from fusionloc.reloc.inference import Predictor, load_run
    from fusionloc.reloc.particle_filter import FilterConfig, ParticleFilter, filter_sequence
    from fusionloc.reloc.posenet import PoseNet
    from fusionloc.reloc.relocalizer import Relocalizer
    from fusionloc.reloc.run_config import TrainConfig
    from fusionloc.reloc.train import train

__all__, __getattr__ = lazy_exports(__name__, {
    "Evaluation": "evaluate", "evaluate_sequence": "evaluate", "Predictor": "inference", "load_run": "inference",
    "FilterConfig": "particle_filter", "ParticleFilter": "particle_filter", "filter_sequence": "particle_filter",
    "PoseNet": "posenet", "Relocalizer": "relocalizer", "TrainConfig": "run_config", "train": "train",
})
