"""TorchRL transforms of pidcrl."""

from pidcrl.transforms.heatmap import MarkerRecovery, PathMask, TrajectoryHeatmap

__all__ = ["TrajectoryHeatmap", "PathMask", "MarkerRecovery"]
