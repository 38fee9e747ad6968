"""PointNMaze: the whole PIDCRL pipeline for this maze (paper Fig. 1).

Phases (the first positional argument; see ``pidcrl.recipe``): ``pidcrl`` (default: PIDCRL with
the palette phase's model, else the Palette checkpoint shipped with pidcrl), ``pipeline``
(teacher -> palette -> pidcrl -> report, skipping what exists), ``teacher`` (OUTPACE, recording
the dataset), ``palette``, ``outpace``, ``none``, the baselines ``hgg``, ``alp_gmm``, ``vds`` and
``goal_gan``, ``report``, ``trainer`` (the PIDCRL run on torchrl's stock ``SACTrainer`` with
pidcrl's hooks, ``pidcrl.trainers``), ``sweep`` (methods x seeds over worker processes or Ray).
Everything lands under
``runs/PointNMaze`` (``--out``)::

    python recipes/point_nmaze.py                       # PIDCRL (novelty selector), 300k steps, seed 0
    python recipes/point_nmaze.py pidcrl --set pidcrl.selector=average   # the paper's selector
    python recipes/point_nmaze.py pipeline --seed 0 1 2
    python recipes/point_nmaze.py pidcrl --set pidcrl.selector=aim_q --seed 0 1 2
    python recipes/point_nmaze.py outpace --seed 0 1 2
    python recipes/point_nmaze.py hgg --seed 0 1 2            # or --set curriculum=hgg on the pidcrl, outpace or none phase
    python recipes/point_nmaze.py none --seed 0 --set agent.hidden=256,256 --set agent.batch_size=256   # compact agent
"""

from pidcrl.agent import AIMConfig, SACConfig
from pidcrl.config import TrainConfig
from pidcrl.curricula.pidcrl import PIDCRLConfig
from pidcrl.palette import PaletteConfig
from pidcrl.recipe import Recipe, run_recipe

# PIDCRL here selects with `novelty` (candidates far from where the episode's heatmap went are
# preferred: a softmax over their pixel distance to it), not the paper's averaging, and the agent is
# the reference's (SAC 3 x 512, batch 512), not SACConfig's compact default (2 x 256, batch 256).
# Measured over seeds 0-4 with that agent (docs/results.md, "The reference's agent size on
# PointNMaze"): novelty first reached success 1.0 at 24,800 steps on average and held it on every
# seed, OUTPACE with the same agent at 28,200, averaging at 33,400; with the compact agent
# averaging took 91,400 and OUTPACE 66,600. `--set pidcrl.selector=average` runs the paper's selector
# (an average that lands in a wall is moved to the nearest free point, pidcrl.project_to_free);
# `--set agent.hidden=256,256 --set agent.batch_size=256` the compact agent (the larger one costs about
# 8x its time on a CPU without native bf16). Evaluation every 1,000 steps (10 episodes) on every maze,
# as the reference did, so steps to the first success 1.0 compare with its curves and Table I.
RECIPE = Recipe(
    rl=TrainConfig(maze="PointNMaze", total_steps=300_000, eval_every=1000, aim=AIMConfig(penalty_coef=25.0),
                   agent=SACConfig(hidden=(512, 512, 512), batch_size=512),
                   pidcrl=PIDCRLConfig(selector="novelty", project_to_free=True)),
    palette=PaletteConfig(resolution=32, steps=3000),
    # the teacher converges long before this budget ends: Palette learns the curriculum from the
    # episodes before its first success (PaletteConfig.max_step)
    palette_until_teacher_success=True,
)


if __name__ == "__main__":
    run_recipe(RECIPE, description=__doc__)
