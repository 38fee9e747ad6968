"""PointNMaze: the whole PIDCRL pipeline for this maze (paper Fig. 1).

Phases (the first positional argument; see ``pidcrl.recipe``): ``pidcrl`` (default: PIDCRL with
the palette phase's model, else the Palette checkpoint shipped with pidcrl), ``pipeline``
(teacher -> palette -> pidcrl -> report, skipping what exists), ``teacher`` (OUTPACE, recording
the dataset), ``palette``, ``outpace``, ``none``, the baselines ``hgg``, ``alp_gmm``, ``vds`` and
``goal_gan``, ``report``. Everything lands under
``runs/PointNMaze`` (``--out``)::

    python recipes/point_nmaze.py                       # PIDCRL, 300k steps, seed 0
    python recipes/point_nmaze.py pipeline --seed 0 1 2
    python recipes/point_nmaze.py pidcrl --set pidcrl.selector=aim_q --seed 0 1 2
    python recipes/point_nmaze.py outpace --seed 0 1 2
    python recipes/point_nmaze.py hgg --seed 0 1 2            # or --set curriculum=hgg on any RL phase
    python recipes/point_nmaze.py none --seed 0 --set agent.hidden=512,512,512 --set agent.batch_size=512
"""

from pidcrl.agent import AIMConfig
from pidcrl.config import TrainConfig
from pidcrl.curricula.pidcrl import PIDCRLConfig
from pidcrl.palette import PaletteConfig
from pidcrl.recipe import Recipe, run_recipe

# PIDCRL uses the paper's best goal selector for this maze (averaging on U and N, Q on Spiral); evaluation
# every 1,000 steps (10 episodes) on every maze, as the reference did, so steps to the first success
# 1.0 compare with its curves and Table I. An average of candidates that lands in a wall is moved to
# the nearest free point (pidcrl.project_to_free): measured to help on U and N, docs/results.md.
RECIPE = Recipe(
    rl=TrainConfig(maze="PointNMaze", total_steps=300_000, eval_every=1000, aim=AIMConfig(penalty_coef=25.0),
                      pidcrl=PIDCRLConfig(selector="average", project_to_free=True)),
    palette=PaletteConfig(resolution=32, steps=3000),
    # the teacher converges long before this budget ends: Palette learns the curriculum from the
    # episodes before its first success (PaletteConfig.max_step)
    palette_until_teacher_success=True,
)

if __name__ == "__main__":
    run_recipe(RECIPE, description=__doc__)
