"""PointSpiralMaze: the whole PIDCRL pipeline for this maze (paper Fig. 1).

Phases (the first positional argument; see ``pidcrl.recipe``): ``pidcrl`` (default: PIDCRL with
the palette phase's model, else the Palette checkpoint shipped with pidcrl), ``pipeline``
(teacher -> palette -> pidcrl -> report, skipping what exists), ``teacher`` (OUTPACE, recording
the dataset), ``palette``, ``outpace``, ``none``, the baselines ``hgg``, ``alp_gmm``, ``vds`` and
``goal_gan``, ``report``, ``trainer`` (the PIDCRL run on torchrl's stock ``SACTrainer`` with
pidcrl's hooks, ``pidcrl.trainers``), ``sweep`` (methods x seeds over worker processes or Ray).
Everything lands under
``runs/PointSpiralMaze`` (``--out``)::

    python recipes/point_spiralmaze.py                       # PIDCRL, 600k steps, seed 0
    python recipes/point_spiralmaze.py pipeline --seed 0 1 2
    python recipes/point_spiralmaze.py pidcrl --set pidcrl.selector=aim_q --seed 0 1 2
    python recipes/point_spiralmaze.py outpace --seed 0 1 2
    python recipes/point_spiralmaze.py hgg --seed 0 1 2            # or --set curriculum=hgg on the pidcrl, outpace or none phase
    python recipes/point_spiralmaze.py none --seed 0 --set agent.hidden=256,256 --set agent.batch_size=256
"""

from pidcrl.agent import AIMConfig, SACConfig
from pidcrl.config import TrainConfig
from pidcrl.curricula.pidcrl import PIDCRLConfig
from pidcrl.palette import PaletteConfig
from pidcrl.recipe import Recipe, run_recipe

# PIDCRL uses the paper's best goal selector for this maze (the Q-function; averaging on U and N); evaluation
# every 1,000 steps (10 episodes) on every maze, as the reference did, so steps to the first success
# 1.0 compare with its curves and Table I. The agent is the reference's (SAC 3 x 512, batch 512), as
# on U and N, where it took PIDCRL and OUTPACE alike to success 1.0 in 2.5-3x fewer steps than
# SACConfig's compact default (docs/results.md); `--set agent.hidden=256,256 --set agent.batch_size=256`
# runs the compact one. On a CPU with native bf16 `--set agent.bf16=true` trains it about 2.5x faster,
# and PIDCRL on PointUMaze learned as fast with it as in fp32 over five seeds (docs/results.md, "bf16
# with the reference's agent"); the comparison's runs on this maze are made with it.
RECIPE = Recipe(
    rl=TrainConfig(maze="PointSpiralMaze", total_steps=600_000, eval_every=1000, aim=AIMConfig(penalty_coef=50.0, buffer_size=20_000),
                   agent=SACConfig(hidden=(512, 512, 512), batch_size=512),
                   pidcrl=PIDCRLConfig(selector="q")),
    palette=PaletteConfig(resolution=32, steps=3000),
    # the teacher converges long before this budget ends: Palette learns the curriculum from the
    # episodes before its first success (PaletteConfig.max_step)
    palette_until_teacher_success=True,
)

if __name__ == "__main__":
    run_recipe(RECIPE, description=__doc__)
