import csv

from pidcrl.cli import main
from pidcrl.mazes import get_maze
from pidcrl.report import find_runs, plot_curriculum_goals, steps_to_success
from pidcrl.train import CURRICULUM_COLUMNS, EVAL_COLUMNS


def _eval_csv(path, success):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVAL_COLUMNS)
        for i, s in enumerate(success):
            w.writerow([1000 * (i + 1), s, 1.0, 100, 0.0, 10.0 * (i + 1)])
    return path


def test_steps_to_success(tmp_path):
    assert steps_to_success(_eval_csv(tmp_path / "a.csv", [0, 0.5, 1.0, 0.9, 1.0])) == 3000
    assert steps_to_success(_eval_csv(tmp_path / "b.csv", [0, 0.5, 0.9])) is None
    assert steps_to_success(tmp_path / "b.csv", level=0.5) == 2000


def test_report_table_and_figure(tmp_path):
    for seed, curve in enumerate([[0, 1, 1], [0, 0, 1], [0, 0.5, 1]]):
        _eval_csv(tmp_path / "m1" / f"seed{seed}" / "eval.csv", curve)
    for seed, curve in enumerate([[0, 0, 1], [0, 0.5, 0]]):  # the last seed ends below its best
        _eval_csv(tmp_path / "m2" / f"seed{seed}" / "eval.csv", curve)
    (tmp_path / "m1" / "seed0" / "summary.json").write_text('{"wall_time_s": 40.0, "curriculum_time_s": 10.0}')
    assert len(find_runs(tmp_path / "m1")) == 3 and find_runs(tmp_path / "m1" / "seed0") == [tmp_path / "m1" / "seed0" / "eval.csv"]
    assert main(["report", f"A={tmp_path / 'm1'}", f"B={tmp_path / 'm2'}", "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text().splitlines()
    # every column, written out: steps to 1.0 as mean +- population std (2,667 +- 471 of 2,000, 3,000,
    # 3,000), the per-seed steps, the mean final success, the last wall time, the curriculum's share
    assert "| A | 3 | 2,667 +- 471 | 2,000-3,000 | 2,000, 3,000, 3,000 | 1.00 | 30 | 25.0 % |" in md
    assert "| B | 2 | - (1 of 2 seeds reach it) | - | 3,000, - | 0.50 | 30 | - |" in md
    # several folders pooled under one label
    assert main(["report", f"AB={tmp_path / 'm1'},{tmp_path / 'm2'}", "--out", str(tmp_path / "pooled")]) == 0
    assert "| AB | 5 | - (4 of 5 seeds reach it) | 2,250-3,000 | 2,000, 3,000, 3,000, 3,000, - | 0.80 | 30 | 25.0 % |" \
        in (tmp_path / "pooled" / "report.md").read_text().splitlines()
    assert (tmp_path / "rep" / "success.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "rep" / "final_distance.png").read_bytes()[:4] == b"\x89PNG"


def test_a_run_that_has_not_finished_says_so_in_its_seed_cell(tmp_path):
    import json

    running = tmp_path / "m" / "seed0"
    _eval_csv(running / "eval.csv", [0, 0.5, 0.5])
    (running / "config.json").write_text(json.dumps({"total_steps": 600_000}))
    done = tmp_path / "m" / "seed1"
    _eval_csv(done / "eval.csv", [0, 0, 0])
    (done / "config.json").write_text(json.dumps({"total_steps": 3_000}))
    (done / "summary.json").write_text('{"wall_time_s": 30.0}')
    assert main(["report", f"M={tmp_path / 'm'}", "--out", str(tmp_path / "rep")]) == 0
    assert "| M | 2 | - | - | - (unfinished, 3k of 600k), - |" in (tmp_path / "rep" / "report.md").read_text()
    # beside another method, the unfinished seed has no Mann-Whitney rank (it would count as never
    # getting there), and the log-rank test takes it as not there by 3,000 steps (z = 2/3 / sqrt(2/9);
    # of the 3 ways to pick N's one seed this is the most extreme, so p = 2 x 1/3)
    _eval_csv(tmp_path / "n" / "seed0" / "eval.csv", [0, 1, 1])
    assert main(["report", f"M={tmp_path / 'm'}", f"N={tmp_path / 'n'}", "--compare", "N", "M",
                 "--out", str(tmp_path / "rep2")]) == 0
    assert "| N vs M | 1 vs 2 | - | - | +1.41 | 0.667 |" in (tmp_path / "rep2" / "report.md").read_text()


def test_seed_curves_hold_a_solved_run_and_leave_an_unfinished_one_open(tmp_path):
    import json

    import numpy as np

    from pidcrl.plotting import ended_solved, seed_curves

    solved = _eval_csv(tmp_path / "solved" / "eval.csv", [0, 1, 1])  # the early stop ended it at 3,000
    (solved.parent / "summary.json").write_text(json.dumps({"stopped": "solved: 2 consecutive evaluations at 1.0"}))
    budget = _eval_csv(tmp_path / "budget" / "eval.csv", [0, 0, 0.5, 0.5, 1])  # ran its whole budget
    (budget.parent / "summary.json").write_text(json.dumps({"stopped": "budget"}))
    running = _eval_csv(tmp_path / "running" / "eval.csv", [0, 0.5])  # no summary: not finished
    assert ended_solved(solved) and not ended_solved(budget) and not ended_solved(running)
    steps, values = seed_curves([solved, budget, running], until=6000)
    assert np.array_equal(steps, [1000, 2000, 3000, 4000, 5000, 6000])
    assert np.array_equal(values[0], [0, 1, 1, 1, 1, 1])  # held at its last evaluation, to `until`
    assert np.array_equal(values[1, :5], [0, 0, 0.5, 0.5, 1]) and np.isnan(values[1, 5])
    assert np.array_equal(values[2, :2], [0, 0.5]) and np.isnan(values[2, 2:]).all()
    # held only up to its own budget where that comes first
    (solved.parent / "config.json").write_text(json.dumps({"total_steps": 4000}))
    steps, values = seed_curves([solved, budget], until=6000)
    assert np.array_equal(steps, [1000, 2000, 3000, 4000, 5000])
    assert np.array_equal(values[0, :4], [0, 1, 1, 1]) and np.isnan(values[0, 4])
    # a run evaluated every 2,000 steps, pooled with one evaluated every 1,000: interpolated between
    sparse = tmp_path / "sparse.csv"
    sparse.write_text("step,success_rate\n2000,0.0\n4000,1.0\n")
    steps, values = seed_curves([sparse, budget])
    assert np.array_equal(steps, [1000, 2000, 3000, 4000, 5000])
    assert np.isnan(values[0, 0]) and np.array_equal(values[0, 1:4], [0, 0.5, 1]) and np.isnan(values[0, 4])


def test_the_dotted_part_of_a_mean_curve_joins_the_solid_part_on_both_sides():
    import numpy as np

    from pidcrl.plotting import partial_mask

    # 3 runs: one has no evaluation at the first step, one ends before the last two
    have = np.array([2, 3, 3, 3, 2, 2])
    assert partial_mask(have, 3).tolist() == [True, True, False, True, True, True]
    assert not partial_mask(np.array([3, 3]), 3).any()
    assert partial_mask(np.array([1, 0, 1]), 2).tolist() == [True, False, True]  # no run: no line


def test_curriculum_picture(tmp_path):
    path = tmp_path / "curriculum.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CURRICULUM_COLUMNS)
        for step in range(100, 2100, 100):
            w.writerow([step, 0, step / 400, 0.0, 0])
    out = plot_curriculum_goals(path, get_maze("PointUMaze"), tmp_path / "c.png")
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_report_draws_the_reference_curves_beside_the_runs(tmp_path):
    _eval_csv(tmp_path / "ours" / "seed0" / "eval.csv", [0, 1, 1])
    ref = tmp_path / "ref"
    ref.mkdir()
    for run, curve in (("a", [0, 0, 0, 1, 1]), ("b", [0, 0, 1, 1, 1])):  # the reference's own file layout
        with open(ref / f"nmaze__mean__{run}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "episode_reward", "episode_success_rate", "step"])
            for i, s in enumerate(curve):
                w.writerow([10.0 * i, 0.0, s, 1000 * i])
    assert steps_to_success(ref / "nmaze__mean__a.csv") == 3000
    assert len(find_runs(str(ref / "nmaze__mean__*.csv"))) == 2
    assert main(["report", f"ours={tmp_path / 'ours'}", "--reference", f"ref={ref / 'nmaze__mean__*.csv'}",
                 "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text().splitlines()
    assert "| ours | 1 | 2,000 +- 0 | - | 2,000 | 1.00 | 30 | - |" in md
    assert "| ref | 2 | 2,500 +- 500 | 2,000-3,000 | 3,000, 2,000 | 1.00 | - | - |" in md  # the reference's files have no wall time
    assert (tmp_path / "rep" / "success.png").read_bytes()[:4] == b"\x89PNG"


def test_rank_test_and_bootstrap_interval():
    from pidcrl.report import bootstrap_ci, rank_test

    t = rank_test([1000, 2000], [3000, None])  # every seed of the first method reaches 1.0 sooner
    assert t == {"u": 0.0, "p": 0.3333333333333333, "n_a": 2, "n_b": 2}  # the exact two-sided p for 2 vs 2
    assert rank_test([3000, None], [1000, 2000])["u"] == 4.0
    assert bootstrap_ci([5.0]) is None and bootstrap_ci([4.0, 4.0]) == (4.0, 4.0)
    lo, hi = bootstrap_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert 1.0 <= lo < 3.0 < hi <= 5.0 and bootstrap_ci([1.0, 2.0, 3.0, 4.0, 5.0]) == (lo, hi)  # seeded


def test_logrank_test_of_censored_seeds(tmp_path):
    import math

    from pidcrl.report import censored_steps, logrank_test

    assert censored_steps(_eval_csv(tmp_path / "a.csv", [0, 1, 0])) == (2000.0, True)
    assert censored_steps(_eval_csv(tmp_path / "b.csv", [0, 0.5, 0.9])) == (3000.0, False)  # not there by its last
    # worked by hand: at 1,000 steps 4 seeds at risk, 1 success (from a): expected 2/4, variance 1/4;
    # at 2,000, 3 at risk (a: 1), 1 success (a): expected 1/3, variance 2/9; at 3,000 only b's seeds
    # are at risk (no variance). z = (2 - 5/6) / sqrt(1/4 + 2/9)
    z = (2 - 5 / 6) / math.sqrt(1 / 4 + 2 / 9)
    t = logrank_test([(1000, True), (2000, True)], [(3000, True), (3000, False)])
    # p by permutation: of the 6 ways to split the 4 seeds 2 and 2, this one has the largest z and
    # its mirror the smallest, so the two-sided p is 2 x 1/6 (the normal approximation says 0.090)
    assert math.isclose(t["z"], z) and math.isclose(t["p"], 1 / 3)
    assert t["n_a"] == t["n_b"] == 2
    assert math.isclose(logrank_test([(3000, True), (3000, False)], [(1000, True), (2000, True)])["z"], -z)
    # a seed stopped early without a success is censored where it stopped, not counted as never
    early = logrank_test([(1000, True), (2000, True)], [(500, False), (3000, True)])
    assert early["p"] > t["p"]
    nothing = logrank_test([(1000, False)], [(2000, False)])  # no success on either side: no test
    assert math.isnan(nothing["z"]) and math.isnan(nothing["p"])
    tied = logrank_test([(1000, True)], [(1000, True)])  # every success at one step: no variance, no test
    assert math.isnan(tied["z"]) and math.isnan(tied["p"])


def test_the_permutation_statistic_is_scipys_logrank():
    import numpy as np
    from scipy.stats import CensoredData, logrank

    from pidcrl.report import _logrank_z

    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(3, 12))
        steps = rng.integers(1, 6, n).astype(float) * 1000  # with ties
        hits = rng.random(n) < 0.6
        hits[0] = True
        in_a = np.zeros(n)
        in_a[rng.permutation(n)[: int(rng.integers(1, n))]] = 1
        a, b = in_a == 1, in_a == 0
        with np.errstate(all="ignore"):
            want = logrank(CensoredData(uncensored=steps[a & hits], right=steps[a & ~hits]),
                           CensoredData(uncensored=steps[b & hits], right=steps[b & ~hits])).statistic
        got = _logrank_z(steps, hits, in_a[None])[0]
        assert (np.isnan(want) and np.isnan(got)) or np.isclose(got, want), (steps, hits, in_a)


def test_solved_share_is_the_kaplan_meier_estimate():
    import numpy as np

    from pidcrl.report import solved_share

    # three seeds get there at 96k, 120k and 131k; a fourth is censored at 20k, before any of them,
    # so each later success takes a third of the remaining share
    s = solved_share([(96e3, True), (120e3, True), (131e3, True), (20e3, False)])
    assert np.array_equal(s["step"], [0, 20e3, 96e3, 120e3, 131e3])
    assert np.allclose(s["share"], [0, 0, 1 / 3, 2 / 3, 1])
    inside = np.isfinite(s["low"])
    assert (s["low"][inside] <= s["share"][inside]).all() and (s["share"][inside] <= s["high"][inside]).all()
    assert 0 < s["low"][2] < 1 / 3 < s["high"][2] < 1
    # a seed censored after a success leaves the share below 1
    assert np.allclose(solved_share([(1000, True), (5000, False)])["share"], [0, 0.5, 0.5])
    never = solved_share([(1000, False), (5000, False)])  # flat at 0 to the longest seed
    assert np.array_equal(never["step"], [0, 5000]) and np.array_equal(never["share"], [0, 0])


def test_report_compares_two_methods(tmp_path):
    for seed, curve in enumerate([[0, 1, 1], [1, 1, 1]]):
        _eval_csv(tmp_path / "fast" / f"seed{seed}" / "eval.csv", curve)
    for seed, curve in enumerate([[0, 0, 1], [0, 0, 0]]):
        _eval_csv(tmp_path / "slow" / f"seed{seed}" / "eval.csv", curve)
    assert main(["report", f"fast={tmp_path / 'fast'}", f"slow={tmp_path / 'slow'}", "--compare", "fast", "slow",
                 "--out", str(tmp_path / "rep")]) == 0
    # Mann-Whitney as below; log-rank: fast's seeds get there at 1,000 and 2,000, slow's at 3,000 and
    # never (censored at 3,000): z = +1.70, p = 0.333 (worked out in test_logrank_test_of_censored_seeds)
    assert "| fast vs slow | 2 vs 2 | 0.0 | 0.333 | +1.70 | 0.333 |" in (tmp_path / "rep" / "report.md").read_text()
    assert (tmp_path / "rep" / "solved.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["report", f"fast={tmp_path / 'fast'}", "--compare", "fast", "nope", "--out", str(tmp_path / "r2")]) == 2


def _curriculum_run(path, rows, maze="PointUMaze"):
    _eval_csv(path / "eval.csv", [0, 1])
    with open(path / "curriculum.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CURRICULUM_COLUMNS)
        w.writerows(rows)
    (path / "config.json").write_text(f'{{"maze": "{maze}", "curriculum": "pidcrl"}}')


def test_report_tabulates_the_curriculum_goals_per_window(tmp_path):
    # seed 0: goals at the start, not reached, for the first 1,000 steps, then at the final goal,
    # reached; seed 1 stops at 1,000 steps with goals at the U's bend (half way), reached
    _curriculum_run(tmp_path / "m" / "seed0", [[s, 0, 0.0, 0.0, 0] for s in range(100, 1100, 100)]
                    + [[s, 0, 0.0, 8.0, 1] for s in range(1100, 2100, 100)])
    _curriculum_run(tmp_path / "m" / "seed1", [[s, 0, 8.0, 4.0, 1] for s in range(100, 1100, 100)])
    _eval_csv(tmp_path / "no-goals" / "seed0" / "eval.csv", [0, 1])  # no curriculum.csv: no row
    assert main(["report", f"A={tmp_path / 'm'}", f"B={tmp_path / 'no-goals'}", "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text().splitlines()
    caption = next(line for line in md if line.startswith("Curriculum goals per"))
    assert caption.startswith("Curriculum goals per 1,000-step window")  # the narrowest width with <= 8 windows
    assert "| method | 0-1k | 1k-2k |" in md
    assert "| A | 50 % / 25 % | 100 % / 100 % (1) |" in md  # reached / progress, each the mean over the seeds
    assert not any(line.startswith("| B |") for line in md[md.index(caption):])
    assert main(["report", f"A={tmp_path / 'm'}", "--goal-window", "2000", "--out", str(tmp_path / "rep2")]) == 0
    assert "| A | 75 % / 50 % |" in (tmp_path / "rep2" / "report.md").read_text().splitlines()
    assert main(["report", f"A={tmp_path / 'm'}", "--goal-window", "0", "--out", str(tmp_path / "rep3")]) == 2
    assert not (tmp_path / "rep3").exists()  # nothing written


def test_a_label_without_runs_is_refused_before_anything_is_written(tmp_path, capsys):
    _eval_csv(tmp_path / "m" / "seed0" / "eval.csv", [0, 1])
    for args in ([f"A={tmp_path / 'm'}", f"B={tmp_path / 'typo'}"],  # a mistyped run directory
                 [f"A={tmp_path / 'm'}", "--reference", f"ref={tmp_path / 'none_*.csv'}"]):  # a glob matching nothing
        out = tmp_path / "rep"
        assert main(["report", *args, "--out", str(out)]) == 2
        assert "no runs found at" in capsys.readouterr().err and not out.exists()
