"""PointNMaze: the pipeline's phases for this maze.

Phases (the first positional argument; each writes a run directory):

* ``teacher`` (default): SAC + HER + AIM under the OUTPACE curriculum, recording every
  training episode (trajectory, its goal, the next goal) to ``<run>/dataset``, the data
  Palette learns from.
* ``baseline``: the same agent aimed straight at the final goal (no curriculum).

Run it directly, with overrides::

    python recipes/point_nmaze.py teacher --steps 40000 --seed 0 1 2 --out runs/PointNMaze/outpace
    python recipes/point_nmaze.py baseline --seed 0 --set agent.hidden=512,512,512 --set agent.batch_size=512
"""

from pidcrl.agent import AIMConfig
from pidcrl.cli import run_recipe
from pidcrl.config import TrainConfig

AGENT = dict(maze="PointNMaze", total_steps=40_000, eval_every=1000, aim=AIMConfig(penalty_coef=25.0))

TEACHER = TrainConfig(curriculum="outpace", record=True, **AGENT)
BASELINE = TrainConfig(curriculum="none", **AGENT)

if __name__ == "__main__":
    run_recipe({"teacher": TEACHER, "baseline": BASELINE}, description=__doc__)
