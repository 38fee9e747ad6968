"""TorchRL transforms of pidcrl."""

from pidcrl.transforms.curriculum_goal import CurriculumGoal
from pidcrl.transforms.heatmap import MarkerRecovery, PathMask, TrajectoryHeatmap

__all__ = ["CurriculumGoal", "TrajectoryHeatmap", "PathMask", "MarkerRecovery"]
