"""Maze descriptions: a maze is data, never an if-chain.

A :class:`MazeSpec` holds everything the rest of pidcrl needs to know about a maze: its map
(gymnasium-robotics convention: row 0 is the top, ``1`` is a wall, anything else is free),
the cell size, the offset between gymnasium-robotics' cell-centred coordinates and the task's
own coordinates, the goal-space bounds, the start, the final goal and the horizon. The three
point mazes of the paper (OUTPACE's tasks) are registered in :data:`MAZES`; any
gymnasium-robotics ``maze_map`` becomes a spec through :meth:`MazeSpec.from_maze_map`.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

__all__ = ["MazeSpec", "MAZES", "ON_REGISTER", "ON_UNREGISTER", "get_maze", "register_maze", "unregister_maze",
           "parse_rows"]

Cell = int | str


def parse_rows(rows: str | Sequence[str]) -> tuple[tuple[Cell, ...], ...]:
    """Parses ``"11111 / 1g001 / ..."`` (or a list of row strings) into a maze map.

    Digits become ints, letters (``r``, ``g``, ``c``) stay strings.
    """
    if isinstance(rows, str):
        rows = [r.strip() for r in rows.split("/")]
    out = []
    for row in rows:
        out.append(tuple(int(c) if c.isdigit() else c for c in row))
    return tuple(out)


def _cell_center(shape, cell_size, offset, row, col) -> np.ndarray:
    """Centre of cell(s) ``(row, col)`` of a ``shape`` map: gymnasium-robotics' formula + offset."""
    rows, cols = shape
    row = np.asarray(row, dtype=np.float64)
    col = np.asarray(col, dtype=np.float64)
    x = (col + 0.5) * cell_size - cols * cell_size / 2 + offset[0]
    y = rows * cell_size / 2 - (row + 0.5) * cell_size + offset[1]
    return np.stack([x, y], axis=-1)


_NEIGHBOURS = ((0, 1), (0, -1), (1, 0), (-1, 0))  # 4-connected cell steps (row, col)


@dataclass(frozen=True)
class MazeSpec:
    """A point maze, described as data.

    Attributes:
        name: short name, for example ``"PointUMaze"``.
        maze_map: rows of cells, row 0 at the top (largest y); ``1`` is a wall.
        cell_size: world size of one cell.
        offset: task coordinates = gymnasium-robotics cell-centred coordinates + offset.
        goal_low: lower corner ``(x, y)`` of the goal space.
        goal_high: upper corner ``(x, y)`` of the goal space.
        start: nominal start position ``(x, y)`` in task coordinates.
        goal: the final (evaluation) goal ``(x, y)`` in task coordinates.
        horizon: episode length in steps.
        start_noise: half-width of the uniform noise on start x, y and heading.
        agent_radius: radius of the agent's disc (walls are inflated by it).
        distance_threshold: success when the agent is within this distance of the goal.
    """

    name: str
    maze_map: tuple[tuple[Cell, ...], ...]
    cell_size: float
    offset: tuple[float, float]
    goal_low: tuple[float, float]
    goal_high: tuple[float, float]
    start: tuple[float, float]
    goal: tuple[float, float]
    horizon: int
    start_noise: float = 0.1
    agent_radius: float = 0.4
    distance_threshold: float = 0.5
    _walls: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        walls = np.array([[c == 1 for c in row] for row in self.maze_map], dtype=bool)
        if walls.ndim != 2 or walls.size == 0:
            raise ValueError(f"maze {self.name!r}: maze_map must be a non-empty rectangle of rows")
        object.__setattr__(self, "_walls", walls)
        for what, pt in (("start", self.start), ("goal", self.goal)):
            if not self.is_free(np.asarray(pt, dtype=np.float64)[None])[0]:
                raise ValueError(f"maze {self.name!r}: {what} {pt} is not in free space; fix the maze map or the {what}")
        if self.horizon <= 0:
            raise ValueError(f"maze {self.name!r}: horizon must be positive, got {self.horizon}")
        if not self.distance_threshold > 0:
            raise ValueError(f"maze {self.name!r}: distance_threshold (the success radius kappa) must be positive, "
                             f"got {self.distance_threshold}; the reference uses 0.5")

    # ------------------------------------------------------------------ grid
    @property
    def walls(self) -> np.ndarray:
        """Boolean wall grid ``[rows, cols]`` (row 0 at the top)."""
        return self._walls

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the map."""
        return self._walls.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World extent of the whole map (walls included): ``(xmin, xmax, ymin, ymax)``."""
        rows, cols = self.shape
        x0 = -cols * self.cell_size / 2 + self.offset[0]
        y0 = -rows * self.cell_size / 2 + self.offset[1]
        return (x0, x0 + cols * self.cell_size, y0, y0 + rows * self.cell_size)

    def cell_center(self, row: np.ndarray | int, col: np.ndarray | int) -> np.ndarray:
        """Task-coordinate centre of cell(s) ``(row, col)``; shape ``[..., 2]``."""
        return _cell_center(self.shape, self.cell_size, self.offset, row, col)

    def cell_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer ``(row, col)`` of the cells holding ``points`` ``[..., 2]`` (may be off-grid)."""
        xmin, _, _, ymax = self.extent
        p = np.asarray(points, dtype=np.float64)
        col = np.floor((p[..., 0] - xmin) / self.cell_size).astype(np.int64)
        row = np.floor((ymax - p[..., 1]) / self.cell_size).astype(np.int64)
        return row, col

    def in_bounds(self, points: np.ndarray) -> np.ndarray:
        """Whether ``points`` ``[..., 2]`` lie inside the goal-space bounds."""
        p = np.asarray(points, dtype=np.float64)
        lo, hi = np.asarray(self.goal_low), np.asarray(self.goal_high)
        return np.all((p >= lo) & (p <= hi), axis=-1)

    def clip_to_bounds(self, points):
        """Clips points ``[..., 2]`` (a numpy array or a torch tensor) into the goal bounds."""
        if isinstance(points, np.ndarray):
            return np.clip(points, self.goal_low, self.goal_high)
        lo = points.new_tensor(self.goal_low)
        hi = points.new_tensor(self.goal_high)
        return points.clamp(min=lo, max=hi)

    def is_free(self, points: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """Whether ``points`` ``[..., 2]`` are in free space.

        A point is free when it lies in a non-wall cell of the map and, with ``margin > 0``,
        at least ``margin`` away from every wall block.
        """
        p = np.asarray(points, dtype=np.float64)
        row, col = self.cell_of(p)
        rows, cols = self.shape
        on_grid = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        free = on_grid.copy()
        free[on_grid] = ~self._walls[row[on_grid], col[on_grid]]
        if margin > 0:
            centers = self.cell_center(*np.nonzero(self._walls))  # [W, 2]
            d = np.abs(p[..., None, :] - centers) - self.cell_size / 2  # [..., W, 2]
            dist = np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)
            free &= np.all(dist >= margin, axis=-1)
        return free

    def free_boxes(self, *, margin: float = 0.0) -> np.ndarray:
        """Free space, walls inflated by ``margin`` with square corners (as the agent's disc
        collides with them: :meth:`wall_segments`), as axis-aligned boxes ``[F, 4]`` of
        ``(x_low, x_high, y_low, y_high)`` whose union it is. Off the grid counts as wall.

        The box edges are the cell edges and those edges moved by ``+-margin``; every box of that
        grid whose centre is at least ``cell_size / 2 + margin`` (max-norm) from every wall
        cell's centre is free."""
        xmin, xmax, ymin, ymax = self.extent
        rows, cols = self.shape
        edges = []
        for lo, hi, n in ((xmin, xmax, cols), (ymin, ymax, rows)):
            e = lo + self.cell_size * np.arange(n + 1)
            edges.append(np.unique(np.clip(np.concatenate([e - margin, e, e + margin]), lo + margin, hi - margin)))
        xs, ys = edges
        cx, cy = np.meshgrid((xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2, indexing="ij")
        centres = np.stack([cx, cy], -1).reshape(-1, 2)
        walls = self.cell_center(*np.nonzero(self._walls))  # [W, 2]
        gap = np.abs(centres[:, None] - walls[None]).max(-1)  # [N, W]
        free = np.all(gap > self.cell_size / 2 + margin, axis=-1)
        ix, iy = np.meshgrid(np.arange(len(xs) - 1), np.arange(len(ys) - 1), indexing="ij")
        ix, iy = ix.reshape(-1)[free], iy.reshape(-1)[free]
        return np.stack([xs[ix], xs[ix + 1], ys[iy], ys[iy + 1]], -1)

    def nearest_free(self, points: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """The nearest points ``[..., 2]`` to ``points`` that are free with walls inflated by
        ``margin`` (:meth:`free_boxes`; ``margin=agent_radius``: where the agent's centre can
        be). Points already there come back unchanged."""
        p = np.asarray(points, dtype=np.float64)
        boxes = self.free_boxes(margin=margin)
        q = np.clip(p[..., None, :], boxes[:, [0, 2]], boxes[:, [1, 3]])  # [..., F, 2]: into every box
        best = np.linalg.norm(q - p[..., None, :], axis=-1).argmin(-1)
        return np.take_along_axis(q, best[..., None, None], axis=-2)[..., 0, :]

    def wall_segments(self, *, inflate: float | None = None) -> np.ndarray:
        """Collision segments ``[S, 2, 2]``: wall faces that border a free cell.

        Each face is pushed out by ``inflate`` (default: the agent radius) and extended by the
        same amount at both ends, so the segments trace the walls inflated by the agent's disc
        (with square corners).
        """
        r = self.agent_radius if inflate is None else inflate
        h = self.cell_size / 2
        rows, cols = self.shape
        segs = []
        for i, j in zip(*np.nonzero(self._walls), strict=True):
            cx, cy = self.cell_center(i, j)
            # (d_row, d_col) neighbour -> outward normal in world (x right, y up)
            for di, dj, nx, ny in ((0, 1, 1, 0), (0, -1, -1, 0), (-1, 0, 0, 1), (1, 0, 0, -1)):
                ni, nj = i + di, j + dj
                if not (0 <= ni < rows and 0 <= nj < cols) or self._walls[ni, nj]:
                    continue
                fx, fy = cx + nx * (h + r), cy + ny * (h + r)
                tx, ty = -ny * (h + r), nx * (h + r)  # tangent, half-length h + r
                segs.append(((fx - tx, fy - ty), (fx + tx, fy + ty)))
        return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)

    def cell_distances(self, point) -> np.ndarray:
        """Steps ``[rows, cols]`` of a shortest 4-connected path over free cells from the cell of
        ``point`` ``(x, y)`` to every cell (breadth-first search); ``-1`` for walls and cells that
        cannot be reached."""
        from collections import deque

        rows, cols = self.shape
        dist = np.full((rows, cols), -1, dtype=np.int64)
        origin = tuple(int(v) for v in self.cell_of(np.asarray(point, dtype=np.float64)))
        if not (0 <= origin[0] < rows and 0 <= origin[1] < cols) or self._walls[origin]:
            return dist
        dist[origin] = 0
        queue = deque([origin])
        while queue:
            cur = queue.popleft()
            for di, dj in _NEIGHBOURS:
                nxt = (cur[0] + di, cur[1] + dj)
                if 0 <= nxt[0] < rows and 0 <= nxt[1] < cols and not self._walls[nxt] and dist[nxt] < 0:
                    dist[nxt] = dist[cur] + 1
                    queue.append(nxt)
        return dist

    def cell_path(self) -> np.ndarray:
        """Centres ``[K, 2]`` of a shortest 4-connected cell path from the start's cell to the
        goal's cell (down the goal's :meth:`cell_distances` from the start)."""
        to_goal = self.cell_distances(self.goal)
        cur = tuple(int(v) for v in self.cell_of(np.asarray(self.start)))
        if to_goal[cur] < 0:
            raise ValueError(f"maze {self.name!r}: no free path from the start to the goal")
        rows, cols = self.shape
        path = [cur]
        while to_goal[cur] > 0:
            cur = next(n for n in ((cur[0] + di, cur[1] + dj) for di, dj in _NEIGHBOURS)
                       if 0 <= n[0] < rows and 0 <= n[1] < cols and to_goal[n] == to_goal[cur] - 1)
            path.append(cur)
        path = np.array(path)
        return self.cell_center(path[:, 0], path[:, 1])

    @property
    def path_steps(self) -> int:
        """Cell steps of a shortest 4-connected path from the start's cell to the goal's
        (:meth:`cell_distances`); ``-1`` when the goal cannot be reached."""
        return self._steps_from_start(self.cell_distances(self.goal))

    def _steps_from_start(self, distances: np.ndarray) -> int:
        """The start cell's entry of a :meth:`cell_distances` array."""
        return int(distances[tuple(int(v) for v in self.cell_of(np.asarray(self.start)))])

    def path_progress(self, points: np.ndarray) -> np.ndarray:
        """How far along the maze from the start towards the final goal ``points`` ``[..., 2]``
        lie: ``1 - steps(cell, goal) / steps(start, goal)`` in cell steps of :meth:`cell_distances`,
        0 in the start's cell and 1 in the goal's (negative beyond the start, in a branch farther
        from the goal); NaN for a point in a wall or off the map."""
        to_goal = self.cell_distances(self.goal)
        whole = self._steps_from_start(to_goal)  # the same BFS, not a second one
        row, col = self.cell_of(points)
        rows, cols = self.shape
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        steps = np.where(inside, to_goal[np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1)], -1)
        return np.where(steps >= 0, 1.0 - steps / max(whole, 1), np.nan)

    # ------------------------------------------------------------ factories
    @classmethod
    def from_maze_map(
        cls,
        maze_map: Sequence[Sequence[Cell]],
        *,
        name: str,
        cell_size: float = 4.0,
        horizon: int = 100,
        start_cell: tuple[int, int] | None = None,
        goal_cell: tuple[int, int] | None = None,
        **kwargs,
    ) -> "MazeSpec":
        """Builds a spec from any gymnasium-robotics ``maze_map``.

        The start is the ``r`` cell (or ``start_cell``, or the first free cell), the goal the
        ``g`` cell (or ``goal_cell``, or the last free cell). Task coordinates put the start at
        the origin, as OUTPACE's tasks do; the goal bounds are the free cells' bounding box.

        Args:
            maze_map: rows of cells, ``1`` for walls.
            name: the maze's name.
            cell_size: world size of a cell.
            horizon: episode length.
            start_cell: ``(row, col)`` of the start, overriding ``r``.
            goal_cell: ``(row, col)`` of the final goal, overriding ``g``.
            **kwargs: other :class:`MazeSpec` fields (``agent_radius``, ...).
        """
        mm = tuple(tuple(c for c in row) for row in maze_map)
        walls = np.array([[c == 1 for c in row] for row in mm], dtype=bool)
        free = np.argwhere(~walls)
        if len(free) == 0:
            raise ValueError(f"maze {name!r} has no free cell")

        def find(letter, given, default):
            if given is not None:
                return tuple(given)
            hits = [(i, j) for i, row in enumerate(mm) for j, c in enumerate(row) if c == letter]
            return hits[0] if hits else tuple(default)

        start_rc = find("r", start_cell, free[0])
        goal_rc = find("g", goal_cell, free[-1])
        gym_start = _cell_center(walls.shape, cell_size, (0.0, 0.0), *start_rc)
        offset = (float(-gym_start[0]), float(-gym_start[1]))
        centers = _cell_center(walls.shape, cell_size, offset, free[:, 0], free[:, 1])
        low = tuple(float(v) for v in centers.min(0) - cell_size / 2)
        high = tuple(float(v) for v in centers.max(0) + cell_size / 2)
        goal = tuple(float(v) for v in _cell_center(walls.shape, cell_size, offset, *goal_rc))
        return cls(
            name=name,
            maze_map=mm,
            cell_size=cell_size,
            offset=offset,
            goal_low=low,
            goal_high=high,
            start=(0.0, 0.0),
            goal=goal,
            horizon=horizon,
            **kwargs,
        )


MAZES: dict[str, MazeSpec] = {}

#: Functions called with every maze :func:`register_maze` adds; :mod:`pidcrl.envs` (imported by
#: ``import pidcrl``) installs the one that registers its gymnasium ids. A list of callbacks
#: rather than an import of :mod:`pidcrl.envs` here keeps this module the bottom layer: it knows
#: nothing of gymnasium, and the paper's mazes below register before any env module exists.
ON_REGISTER: list[Callable[[MazeSpec], None]] = []
#: Functions called with every maze :func:`unregister_maze` removes (the same arrangement).
ON_UNREGISTER: list[Callable[[MazeSpec], None]] = []


def register_maze(spec: MazeSpec, *, overwrite: bool = False) -> MazeSpec:
    """Adds a maze to :data:`MAZES` and registers its gymnasium ids ``pidcrl/<name>-v0`` (single
    and vector env; through :data:`ON_REGISTER`), so that ``gym.make`` and ``make_env`` know it.

    Raises:
        ValueError: a different maze of that name is already registered (without ``overwrite``).
    """
    if spec.name in MAZES and not overwrite and MAZES[spec.name] != spec:
        raise ValueError(f"a different maze named {spec.name!r} is already registered; pass overwrite=True")
    MAZES[spec.name] = spec
    for hook in ON_REGISTER:
        hook(spec)
    return spec


def unregister_maze(name: str) -> MazeSpec:
    """Removes the maze ``name`` from :data:`MAZES` and its gymnasium ids (through
    :data:`ON_UNREGISTER`); the inverse of :func:`register_maze`, for a maze added for a while
    (a notebook, a test).

    Raises:
        ValueError: for an unknown name (as :func:`get_maze`).
    """
    spec = get_maze(name)
    del MAZES[spec.name]
    for hook in ON_UNREGISTER:
        hook(spec)
    return spec


def get_maze(name: str | MazeSpec) -> MazeSpec:
    """Returns the registered maze ``name`` (``"PointUMaze"``, ``"pidcrl/PointUMaze-v0"``, ...).

    Raises:
        ValueError: for an unknown name, listing the known ones and the closest match.
    """
    if isinstance(name, MazeSpec):
        return name
    key = name.removeprefix("pidcrl/").removesuffix("-v0")
    if key in MAZES:
        return MAZES[key]
    close = difflib.get_close_matches(key, list(MAZES), n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown maze {name!r}.{hint} Known mazes: {', '.join(sorted(MAZES))}.")


# The three point mazes of the paper (OUTPACE's tasks); see shared reference section 1.
register_maze(
    MazeSpec(
        name="PointUMaze",
        maze_map=parse_rows("11111 / 1g001 / 11101 / 1r001 / 11111"),
        cell_size=4.0,
        offset=(4.0, 4.0),
        goal_low=(-2.0, -2.0),
        goal_high=(10.0, 10.0),
        start=(0.0, 0.0),
        goal=(0.0, 8.0),
        horizon=100,
    )
)
register_maze(
    MazeSpec(
        name="PointNMaze",
        maze_map=parse_rows("11111 / 100g1 / 10111 / 10001 / 11101 / 1r001 / 11111"),
        cell_size=4.0,
        offset=(4.0, 8.0),
        goal_low=(-2.0, -2.0),
        goal_high=(10.0, 18.0),
        start=(0.0, 0.0),
        goal=(8.0, 16.0),
        horizon=100,
    )
)
register_maze(
    MazeSpec(
        name="PointSpiralMaze",
        maze_map=parse_rows("1111111 / 1000001 / 1011101 / 101r001 / 1011111 / 10000g1 / 1111111"),
        cell_size=4.0,
        offset=(0.0, 0.0),
        goal_low=(-10.0, -10.0),
        goal_high=(10.0, 10.0),
        start=(0.0, 0.0),
        goal=(8.0, -8.0),
        horizon=200,
    )
)
