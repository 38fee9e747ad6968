"""TorchRL transforms of pidcrl."""

from pidcrl.transforms.curriculum_goal import CurriculumGoal
from pidcrl.transforms.heatmap import MarkerRecovery, PathMask, TrajectoryHeatmap
from pidcrl.transforms.palette import PaletteInpainting

__all__ = ["CurriculumGoal", "TrajectoryHeatmap", "PathMask", "MarkerRecovery", "PaletteInpainting"]
