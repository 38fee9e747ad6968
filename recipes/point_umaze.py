"""PointUMaze: the whole PIDCRL pipeline for this maze (paper Fig. 1).

Phases (the first positional argument; see ``pidcrl.recipe``): ``pidcrl`` (default: PIDCRL with
the palette phase's model, else the Palette checkpoint shipped with pidcrl), ``pipeline``
(teacher -> palette -> pidcrl -> report, skipping what exists), ``teacher`` (OUTPACE, recording
the dataset), ``palette``, ``outpace``, ``none``, the baselines ``hgg``, ``alp_gmm``, ``vds`` and
``goal_gan``, ``report``, ``trainer`` (the PIDCRL run on torchrl's stock ``SACTrainer`` with
pidcrl's hooks, ``pidcrl.trainers``), ``sweep`` (methods x seeds over worker processes or Ray).
Everything lands under
``runs/PointUMaze`` (``--out``)::

    python recipes/point_umaze.py                       # PIDCRL, 40k steps, seed 0
    python recipes/point_umaze.py pipeline --seed 0 1 2
    python recipes/point_umaze.py pidcrl --set pidcrl.selector=aim_q --seed 0 1 2
    python recipes/point_umaze.py outpace --seed 0 1 2
    python recipes/point_umaze.py trainer --seed 0 1 2   # the same PIDCRL settings on torchrl's SACTrainer
    python recipes/point_umaze.py hgg --seed 0 1 2            # or --set curriculum=hgg on the pidcrl, outpace or none phase
    python recipes/point_umaze.py none --seed 0 --set agent.hidden=256,256 --set agent.batch_size=256  # compact agent
"""

from pidcrl.agent import AIMConfig, SACConfig
from pidcrl.config import TrainConfig
from pidcrl.curricula.pidcrl import PIDCRLConfig
from pidcrl.palette import PaletteConfig
from pidcrl.recipe import Recipe, run_recipe

# PIDCRL uses the paper's best goal selector for this maze (averaging here and on N, Q on Spiral); evaluation
# every 1,000 steps (10 episodes) on every maze, as the reference did, so steps to the first success
# 1.0 compare with its curves and Table I. An average of candidates that lands in a wall is moved to
# the nearest free point (pidcrl.project_to_free): measured to help on U and N, docs/results.md.
# The agent is the reference's (SAC 3 x 512, batch 512), not SACConfig's compact default (2 x 256,
# batch 256): with it PIDCRL held success 1.0 to the end of the 40k steps, with the compact one on
# 2 of 5 seeds (docs/results.md, "The reference's agent size"). It costs about 8x the compact
# agent's time on a CPU without native bf16; `--set agent.hidden=256,256 --set agent.batch_size=256`
# runs the compact one (as `make demo` does).
RECIPE = Recipe(
    rl=TrainConfig(maze="PointUMaze", total_steps=40_000, eval_every=1000, aim=AIMConfig(penalty_coef=25.0),
                   agent=SACConfig(hidden=(512, 512, 512), batch_size=512),
                   pidcrl=PIDCRLConfig(selector="average", project_to_free=True)),
    palette=PaletteConfig(resolution=32, steps=3000),
)

if __name__ == "__main__":
    run_recipe(RECIPE, description=__doc__)
