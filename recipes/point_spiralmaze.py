"""PointSpiralMaze: SAC + HER + AIM aimed straight at the final goal (the no-curriculum baseline).

Run it directly, with overrides::

    python recipes/point_spiralmaze.py --steps 40000 --seed 0 1 2 --out runs/PointSpiralMaze/none
    python recipes/point_spiralmaze.py --set agent.hidden=512,512,512 --set agent.batch_size=512

Later stages of the pipeline (teacher recording, Palette, PIDCRL) extend this recipe.
"""

from pidcrl.agent import AIMConfig
from pidcrl.cli import run_recipe
from pidcrl.config import TrainConfig

CONFIG = TrainConfig(
    maze="PointSpiralMaze",
    curriculum="none",
    total_steps=40_000,
    eval_every=1000,
    aim=AIMConfig(penalty_coef=50.0),
)

if __name__ == "__main__":
    run_recipe(CONFIG, description=__doc__)
