"""pidcrl: Palette inpainting diffusion curriculum RL on the TorchRL stack."""

import os

# MuJoCo picks its OpenGL back-end when it is first imported: headless EGL unless told otherwise.
os.environ.setdefault("MUJOCO_GL", "egl")

from pidcrl.mazes import MAZES, MazeSpec, get_maze, register_maze, unregister_maze
from pidcrl import envs as envs  # registers the gymnasium ids

__version__ = "0.1.0"
__all__ = ["MAZES", "MazeSpec", "get_maze", "register_maze", "unregister_maze", "envs", "__version__"]
