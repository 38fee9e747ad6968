"""MuJoCo model of a maze, generated from its :class:`~pidcrl.mazes.MazeSpec`."""

from __future__ import annotations

import math

from pidcrl.mazes import MazeSpec

__all__ = ["maze_xml", "TOP_CAMERA"]

TOP_CAMERA = "top"
_WALL_HEIGHT = 1.0


def maze_xml(spec: MazeSpec, *, width: int = 480, height: int = 480) -> str:
    """MJCF of the maze: a floor, one box per wall cell, the point (slide x, slide y, hinge yaw)
    and a goal site; a top-down camera ``"top"`` frames the whole map.

    Args:
        spec: the maze.
        width: offscreen buffer width the renderer may use.
        height: offscreen buffer height the renderer may use.
    """
    xmin, xmax, ymin, ymax = spec.extent
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    half_w, half_h = (xmax - xmin) / 2, (ymax - ymin) / 2
    h = spec.cell_size / 2
    fovy = 45.0
    # distance at which the vertical field of view covers the map (the renderer's aspect covers x)
    z = max(half_h, half_w * height / width) / math.tan(math.radians(fovy / 2)) + _WALL_HEIGHT
    walls = []
    for k, (i, j) in enumerate(zip(*spec.walls.nonzero(), strict=True)):
        x, y = spec.cell_center(i, j)
        walls.append(
            f'<geom name="wall_{k}" type="box" pos="{x:g} {y:g} {_WALL_HEIGHT / 2:g}" '
            f'size="{h:g} {h:g} {_WALL_HEIGHT / 2:g}" material="wall"/>'
        )
    r = spec.agent_radius
    gx, gy = spec.goal
    return f"""
<mujoco model="{spec.name}">
  <option timestep="0.02"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <material name="wall" rgba="0.45 0.45 0.5 1"/>
    <material name="floor" rgba="0.92 0.92 0.9 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" pos="{cx:g} {cy:g} 0" size="{half_w:g} {half_h:g} 0.1" material="floor"/>
    {chr(10).join(walls)}
    <camera name="{TOP_CAMERA}" pos="{cx:g} {cy:g} {z:g}" xyaxes="1 0 0 0 1 0" fovy="{fovy:g}"/>
    <site name="goal" type="cylinder" pos="{gx:g} {gy:g} 0.01" size="{spec.distance_threshold:g} 0.01" rgba="0.1 0.7 0.1 0.8"/>
    <body name="point" pos="0 0 {r:g}">
      <joint name="x" type="slide" axis="1 0 0" limited="false"/>
      <joint name="y" type="slide" axis="0 1 0" limited="false"/>
      <joint name="yaw" type="hinge" axis="0 0 1" limited="false"/>
      <geom name="point" type="sphere" size="{r:g}" rgba="0.85 0.2 0.2 1" contype="0" conaffinity="0"/>
      <geom name="nose" type="capsule" fromto="0 0 0 {1.5 * r:g} 0 0" size="{r / 4:g}" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""
