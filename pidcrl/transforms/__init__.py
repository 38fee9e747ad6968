"""TorchRL transforms of pidcrl."""

from pidcrl.transforms.curriculum_goal import CurriculumGoal
from pidcrl.transforms.goal_selection import (
    SELECTORS,
    AIMQSelection,
    AIMSelection,
    AverageSelection,
    GoalSelection,
    MazeProgressSelection,
    NoveltySelection,
    QSelection,
    ScoreSelection,
    make_selector,
    register_selector,
)
from pidcrl.transforms.heatmap import MarkerRecovery, PathMask, TrajectoryHeatmap
from pidcrl.transforms.palette import PaletteInpainting

__all__ = ["CurriculumGoal", "TrajectoryHeatmap", "PathMask", "MarkerRecovery", "PaletteInpainting", "GoalSelection",
           "ScoreSelection", "AverageSelection", "AIMSelection", "QSelection", "AIMQSelection",
           "MazeProgressSelection", "NoveltySelection", "SELECTORS",
           "register_selector", "make_selector"]
