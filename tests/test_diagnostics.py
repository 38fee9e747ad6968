"""`pidcrl selection`: a PIDCRL run's goal selection replayed from its checkpoint."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from pidcrl.checkpoint import CheckpointError
from pidcrl.cli import main
from pidcrl.config import ConfigError
from pidcrl.diagnostics import diagnose_selection, last_episodes
from pidcrl.train import train

sys.path.insert(0, str(Path(__file__).parent))
from test_train import tiny_config  # noqa: E402


def test_last_episodes_follows_the_write_cursor_around_a_full_buffer():
    # capacity 6, horizon 2: episodes a(0,1) b(2,3) c(4,5) then d overwrote positions 0,1
    rows = torch.tensor([30, 31, 10, 11, 20, 21])
    data = TensorDict({"x": rows}, [6])
    got = last_episodes(data, cursor=2, capacity=6, horizon=2, count=2)
    assert got.shape == (2, 2) and got["x"].tolist() == [[20, 21], [30, 31]]
    # not yet full: the newest rows are the last ones
    got = last_episodes(data[:4], cursor=4, capacity=6, horizon=2, count=5)  # asks for more than there are
    assert got["x"].tolist() == [[30, 31], [10, 11]]
    with pytest.raises(CheckpointError, match="less than one episode"):
        last_episodes(data[:1], cursor=1, capacity=6, horizon=2, count=1)


@pytest.fixture(scope="module")
def q_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("sel") / "run"
    train(tiny_config("curriculum=pidcrl", "pidcrl.k=4", "pidcrl.selector=q"), run, progress=False)
    return run


def test_selection_diagnosis_replays_the_runs_selector(q_run, tmp_path, capsys):
    d = diagnose_selection(q_run, episodes=3)
    assert d.selector == "q" and d.step == 400 and d.valid.shape == (3, 4) and d.positions.shape[:2] == (3, 100)
    assert (d.valid.sum(-1) >= 2).any()  # an episode with candidates to rank
    for e in range(3):  # softmax(Q / temperature) over the valid candidates, Q the run's own critic
        v = d.valid[e]
        if v.any():
            np.testing.assert_allclose(d.probs[e][v], torch.softmax(torch.tensor(d.scores[e][v]), 0).numpy(), rtol=1e-4)
            assert (d.probs[e][~v] == 0).all()
    ok = np.isfinite(d.progress)
    assert ((d.progress[ok] >= 0) & (d.progress[ok] <= 1)).all() and (d.frontier >= 0).all()
    s = d.summary()
    assert s["episodes"] == 3 and 0 <= s["valid_fraction"] <= 1 and "largest_probability" in s

    assert main(["selection", str(q_run), "--out", str(tmp_path / "sel"), "--episodes", "3"]) == 0
    assert "rank correlation of score and path progress" in capsys.readouterr().out
    with open(tmp_path / "sel" / "candidates.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and {r["valid"] for r in rows} <= {"0", "1"}
    assert (tmp_path / "sel" / "selection.png").read_bytes()[:4] == b"\x89PNG"

    # another selector on the same episodes and networks: averaging has no scores
    avg = diagnose_selection(q_run, episodes=3, overrides=["pidcrl.selector=average"])
    assert avg.selector == "average" and np.isnan(avg.probs).all() and "largest_probability" not in avg.summary()
    with pytest.raises(ConfigError, match="only the curriculum's settings"):
        diagnose_selection(q_run, overrides=["agent.batch_size=3"])


def test_selection_diagnosis_refuses_a_run_without_pidcrl(tmp_path, capsys):
    run = tmp_path / "none"
    train(tiny_config("total_steps=200"), run, progress=False)
    with pytest.raises(ConfigError, match="give it a PIDCRL run directory"):
        diagnose_selection(run)
    walk = tmp_path / "walk"
    train(tiny_config("total_steps=200", "curriculum=pidcrl", "pidcrl.k=2", "random_walk_buffer=0.2"), walk, progress=False)
    with pytest.raises(ConfigError, match="holds cut episodes"):
        diagnose_selection(walk)
    assert main(["selection", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "is not a run directory (no config.json)" in err and "--resume" not in err


def test_selection_summary_on_hand_made_proposals():
    from pidcrl.diagnostics import SelectionDiagnosis

    nan = np.nan
    # two episodes, 3 candidates: episode 0's selector prefers the candidate behind the frontier
    progress = np.array([[0.1, 0.5, 0.9], [0.2, nan, 0.6]])
    valid = np.array([[True, True, True], [True, False, True]])
    probs = np.array([[0.7, 0.2, 0.1], [0.5, 0.0, 0.5]])
    scores = np.array([[3.0, 2.0, 1.0], [0.0, nan, 0.0]])
    d = SelectionDiagnosis(maze="PointUMaze", selector="q", temperature=1.0, step=10, frontier=np.array([0.3, 0.4]),
                           episode_goal=np.array([0.2, 0.3]), goals=np.zeros((2, 3, 2)), valid=valid, progress=progress,
                           scores=scores, probs=probs, chosen_progress=np.array([0.1, 0.6]),
                           chosen_goal=np.zeros((2, 2)), positions=np.zeros((2, 4, 2)))
    s = d.summary()
    assert s["valid_fraction"] == pytest.approx(5 / 6)
    assert s["candidates"] == pytest.approx(np.mean([0.1, 0.5, 0.9, 0.2, 0.6]))
    assert s["farthest_candidate"] == pytest.approx(0.75) and s["chosen"] == pytest.approx(0.35)
    assert s["candidates_beyond_frontier"] == pytest.approx(3 / 5) and s["episodes_with_a_candidate_beyond"] == 1.0
    assert s["probability_beyond_frontier"] == pytest.approx((0.3 + 0.5) / 2)
    assert s["largest_probability"] == pytest.approx(0.6)
    # episode 0: scores fall as progress rises (rho -1); episode 1 has 2 valid candidates only
    assert s["score_progress_rank_correlation"] == pytest.approx(-1.0)
