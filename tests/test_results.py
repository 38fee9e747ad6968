"""`pidcrl results`: every report of a manifest and the document's result blocks, from run directories."""

import csv
import json
import re
import shlex
from pathlib import Path

import pytest

from pidcrl.cli import labelled, main, make_parser
from pidcrl.results import ResultsError, _paths, load_manifest, table1, update_markdown
from pidcrl.train import CURRICULUM_COLUMNS, EVAL_COLUMNS

ROOT = Path(__file__).parents[1]

# method -> per seed, the success rate of each evaluation (every 1,000 steps)
CURVES = {"A": [[0, 1, 1, 1], [0, 0, 0, 1]],      # first 1.0 at 2,000 and 4,000: 3,000 +- 1,000
          "B": [[0, 0, 1, 1], [0, 0.5, 0.5, 0.5]]}  # 3,000 and never

PROSE_BEFORE = "# Results\n\nSome prose that `pidcrl results` must keep.\n\n"
PROSE_MIDDLE = "\n\nMore prose, with a table of its own:\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n"
PROSE_AFTER = "\n\nThe end.\n"


def _run_dir(path: Path, curve, *, summary=None):
    path.mkdir(parents=True)
    with open(path / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVAL_COLUMNS)
        for i, s in enumerate(curve):
            w.writerow([1000 * (i + 1), s, 1.0, 100, 0.0, 10.0 * (i + 1)])
    with open(path / "curriculum.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CURRICULUM_COLUMNS)
        for step in range(100, 4100, 100):
            w.writerow([step, 0, step / 800, 0.0, 0])
    (path / "config.json").write_text(json.dumps({"maze": "PointUMaze", "curriculum": "none"}))
    if summary:
        (path / "summary.json").write_text(json.dumps(summary))


def _fixture(tmp_path: Path, *, groups=None, marker="cmp") -> tuple[Path, Path]:
    for method, curves in CURVES.items():
        for seed, curve in enumerate(curves):
            summary = {"wall_time_s": 40.0, "curriculum_time_s": 10.0} if (method, seed) == ("A", 0) else None
            _run_dir(tmp_path / "runs" / method / f"seed{seed}", curve, summary=summary)
    groups = groups or {"A": "runs/A", "B": ["runs/B/seed0", "runs/B/seed1"]}
    manifest = tmp_path / "docs" / "results" / "manifest.toml"
    manifest.parent.mkdir(parents=True)
    manifest.write_text("\n".join([
        'root = "../.."', 'markdown = "docs/results.md"', "",
        "[[comparison]]", 'id = "cmp"', 'title = "PointUMaze, fixture"', 'out = "docs/results/cmp"',
        'compare = [["A", "B"]]', "[comparison.groups]", *(f"{k} = {json.dumps(v)}" for k, v in groups.items()), "",
        "[[table1]]", 'maze = "PointUMaze"', 'label = "A"', 'comparison = "cmp"', 'paper = "PIDCRL"', "",
        "[[table1]]", 'maze = "PointUMaze"', 'label = "B"', 'comparison = "cmp"', 'paper = "OUTPACE"', "",
        "[[table1]]", 'maze = "PointSpiralMaze"', 'label = "PIDCRL, Q-function"', 'paper = "PIDCRL"', ""]))
    doc = tmp_path / "docs" / "results.md"
    doc.write_text(PROSE_BEFORE + f"<!-- results:{marker} -->\nan outdated table\n<!-- /results:{marker} -->"
                   + PROSE_MIDDLE + "<!-- results:table1 -->\n<!-- /results:table1 -->" + PROSE_AFTER)
    return manifest, doc


def _block(text: str, mid: str) -> list[str]:
    body = text.split(f"<!-- results:{mid} -->\n", 1)[1].split(f"<!-- /results:{mid} -->", 1)[0]
    return body.splitlines()


def test_results_writes_every_figure_and_the_tables_between_the_markers(tmp_path, capsys):
    manifest, doc = _fixture(tmp_path)
    assert main(["results", str(manifest)]) == 0
    out = tmp_path / "docs" / "results" / "cmp"
    for name in ("success.png", "final_distance.png", "solved.png", "goals_A.png", "goals_B.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    printed = capsys.readouterr().out
    assert f"wrote {out / 'report.md'} and its figures" in printed and f"wrote {doc}" in printed

    text = doc.read_text()
    block = _block(text, "cmp")
    assert block[0] == "" and block[-1] == ""  # blank lines set the table off from the markers
    # steps to the first 1.0: A 2,000 and 4,000 (3,000 +- 1,000), B 3,000 and never; final success,
    # last wall time, the curriculum's share (A seed 0's summary.json: 10 of 40 s)
    assert "| A | 2 | 3,000 +- 1,000 | 2,000-4,000 | 2,000, 4,000 | 1.00 | 40 | 25.0 % |" in block
    assert "| B | 2 | - (1 of 2 seeds reach it) | - | 3,000, - | 0.75 | 40 | - |" in block
    # the compare pair's rank tests: Mann-Whitney (A's 4,000 > B's 3,000) and log-rank (B's second
    # seed not there by its last evaluation, 4,000)
    assert "| A vs B | 2 vs 2 | 1.0 | 0.667 | +0.78 | 0.667 |" in block
    assert "an outdated table" not in text
    assert not any(line.startswith(("#", "![")) for line in block)  # no heading, no figure lines
    assert _block(text, "table1") == [
        "",
        "| maze | method | report | steps to the first success 1.0, mean +- std (seeds reaching it / seeds) "
        "| per seed | paper, Table I (5 runs) |",
        "|---|---|---|---|---|---|",
        "| PointUMaze | A | cmp | 3,000 +- 1,000 (2 / 2) | 2,000, 4,000 | 25,400 +- 1,020 |",
        "| PointUMaze | B | cmp | 3,000 (1 / 2) | 3,000, - | 29,800 +- 4,166 |",
        "| PointSpiralMaze | PIDCRL, Q-function | - | not run | | 234,125 +- 23,089 |",
        ""]
    # the prose outside the markers, untouched
    assert text.startswith(PROSE_BEFORE + "<!-- results:cmp -->\n")
    assert "<!-- /results:cmp -->" + PROSE_MIDDLE + "<!-- results:table1 -->\n" in text
    assert text.endswith("<!-- /results:table1 -->" + PROSE_AFTER)

    # a second run rewrites the same document
    assert main(["results", str(manifest)]) == 0
    assert doc.read_text() == text
    assert f"wrote {doc}" not in capsys.readouterr().out  # unchanged, so not written


def test_a_marker_without_a_comparison_is_an_error_naming_the_fix(tmp_path, capsys):
    manifest, doc = _fixture(tmp_path, marker="nope")
    before = doc.read_text()
    assert main(["results", str(manifest)]) == 2
    err = capsys.readouterr().err
    assert "<!-- results:nope -->" in err and 'add a [[comparison]] with id = "nope" to the manifest' in err
    assert doc.read_text() == before and not (tmp_path / "docs" / "results" / "cmp").exists()  # nothing written


def test_a_missing_run_directory_is_an_error_naming_the_fix(tmp_path, capsys):
    manifest, doc = _fixture(tmp_path, groups={"A": "runs/A", "B": "runs/B,runs/typo"})
    assert main(["results", str(manifest)]) == 2
    err = capsys.readouterr().err
    assert "group 'B'" in err and "runs/typo" in err and "fix the path in the manifest" in err
    assert main(["results", str(tmp_path / "none.toml")]) == 2
    assert "no manifest at" in capsys.readouterr().err


def test_markers_must_open_and_close():
    assert update_markdown("a\n<!-- results:x -->\nold\n<!-- /results:x -->\nb\n", {"x": "new"}) == \
        "a\n<!-- results:x -->\n\nnew\n\n<!-- /results:x -->\nb\n"
    with pytest.raises(ResultsError, match=r"add <!-- /results:x --> on a line after it"):
        update_markdown("<!-- results:x -->\nold\n", {"x": "new"})
    with pytest.raises(ResultsError, match=r"closes a block that is not open"):
        update_markdown("old\n<!-- /results:x -->\n", {"x": "new"})
    with pytest.raises(ResultsError, match=r"add \[\[table1\]\] rows"):
        update_markdown("<!-- results:table1 -->\n<!-- /results:table1 -->\n", {"x": "new"})


def test_the_repository_manifest_covers_the_results_document():
    manifest = load_manifest(ROOT / "docs" / "results" / "manifest.toml")  # every run directory and glob is there
    text = (ROOT / "docs" / "results.md").read_text()
    ids = re.findall(r"^<!-- results:(\S+) -->$", text, re.MULTILINE)
    assert set(ids) == {*manifest.comparisons, "table1"}
    # the committed Table I is what the kept run directories give (the reference implementation's
    # eight PointNMaze runs are the paper's PIDCRL figure)
    assert "\n".join(_block(text, "table1")).strip() == table1(manifest)
    assert "| PointNMaze | PIDCRL averaging (reference implementation) | nmaze-reference-mask | 87,625 +- 21,702 (8 / 8)" \
        in table1(manifest)


def _quoted_report_commands(text: str) -> list[list[str]]:
    """Each ``pidcrl report`` command of the document's code blocks, as the shell would pass it:
    continuation lines joined and the block's ``NAME=value`` variables expanded."""
    commands = []
    for block in re.findall(r"^```[a-z]*\n(.*?)^```[ \t]*$", text, re.MULTILINE | re.DOTALL):
        if "pidcrl report" not in block:
            continue
        lines = block.replace("\\\n", " ").splitlines()
        variables = dict(re.findall(r"^([A-Za-z_]\w*)=(\S+)\s*$", block, re.MULTILINE))
        for line in lines:
            if line.startswith("pidcrl report "):
                for name in sorted(variables, key=len, reverse=True):
                    line = line.replace(f"${name}", variables[name])
                assert "$" not in line, f"docs/results.md: a variable is not set in its block: {line[:120]}"
                commands.append(shlex.split(line, comments=True)[1:])
    return commands


def test_the_results_document_quotes_each_comparison_as_its_manifest_entry():
    # the `pidcrl report` command quoted for each comparison, parsed by pidcrl's own command line,
    # names the manifest's labels and run directories, references, rank tests, --out, --title and
    # --goal-window, so the two cannot drift apart
    manifest = load_manifest(ROOT / "docs" / "results" / "manifest.toml")
    argvs = _quoted_report_commands((ROOT / "docs" / "results.md").read_text())
    commands = [make_parser().parse_args(argv) for argv in argvs]
    assert commands and all(c.command == "report" for c in commands)
    for comparison in manifest.comparisons.values():
        out = comparison.out.relative_to(ROOT)
        quoted = [c for c in commands if c.out == out]
        assert len(quoted) == 1, f"docs/results.md should quote one `pidcrl report ... --out {out.as_posix()}`"
        command = quoted[0]
        # in the manifest's order, which is the order of the report's rows and colours
        runs = [(label, _paths(dirs, ROOT)) for label, dirs in labelled(command.runs).items()]
        assert runs == list(comparison.groups.items()), comparison.id
        references = [(label, str(ROOT / g)) for label, g in labelled(command.reference).items()]
        assert references == list(comparison.references.items()), comparison.id
        assert [tuple(pair) for pair in command.compare] == comparison.compare, comparison.id
        assert command.title == comparison.title, comparison.id
        assert command.goal_window == comparison.goal_window, comparison.id
    assert len(commands) == len(manifest.comparisons), "docs/results.md quotes a report the manifest does not have"


def test_quoted_commands_are_read_as_the_shell_reads_them():
    text = ('```\nR=docs/runs\npidcrl report "A, b=$R/a" "C=$R/c,$R/c2" \\\n  --reference "D=x/*.csv" '
            '--compare "A, b" "C" \\\n  --out out/x --title "T"   # a comment\n```\n')
    (argv,) = _quoted_report_commands(text)
    args = make_parser().parse_args(argv)
    assert labelled(args.runs) == {"A, b": "docs/runs/a", "C": "docs/runs/c,docs/runs/c2"}
    assert labelled(args.reference) == {"D": "x/*.csv"}
    assert args.compare == [["A, b", "C"]] and args.out == Path("out/x") and args.title == "T"


def test_a_comparison_sets_its_goal_window(tmp_path):
    manifest, doc = _fixture(tmp_path)
    text = manifest.read_text().replace('compare = [["A", "B"]]', 'compare = [["A", "B"]]\ngoal_window = 2000')
    manifest.write_text(text)
    assert load_manifest(manifest).comparisons["cmp"].goal_window == 2000
    assert main(["results", str(manifest)]) == 0
    block = _block(doc.read_text(), "cmp")
    assert any(line.startswith("Curriculum goals per 2,000-step window") for line in block)
    assert "| method | 0-2k | 2k-4k |" in block
    for bad in ("0", "1.5", '"20k"'):
        manifest.write_text(text.replace("goal_window = 2000", f"goal_window = {bad}"))
        with pytest.raises(ResultsError, match="goal_window must be a positive whole number of steps"):
            load_manifest(manifest)


def test_run_stretches_table_from_a_run_directory(tmp_path):
    """benchmarks/run_stretches.py (docs/results.md's table of the Spiral seeds' stretches): per
    stretch the best success, the distance range, the goals' progress and the goals reached."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("run_stretches", ROOT / "benchmarks" / "run_stretches.py")
    stretches = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stretches)
    run = tmp_path / "run"
    run.mkdir()
    with open(run / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVAL_COLUMNS)
        for step, success, distance in [(1000, 0, 3), (2000, 0.5, 2), (3000, 1, 1), (4000, 0, 4)]:
            w.writerow([step, success, distance, 100, 0.0, step / 100])
    with open(run / "curriculum.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CURRICULUM_COLUMNS)
        # PointUMaze: the start (0, 0) is 0 % along, the goal (0, 8) 100 %; two goals a 1k window
        for step, (x, y), reached in [(500, (0, 0), 1), (1000, (0, 0), 1), (1500, (0, 0), 0), (2000, (0, 8), 1),
                                      (2500, (0, 8), 1), (3000, (0, 8), 1), (3500, (0, 8), 0), (4000, (0, 8), 0)]:
            w.writerow([step, 0, x, y, reached])
    (run / "config.json").write_text(json.dumps({"maze": "PointUMaze", "curriculum": "outpace"}))
    lines = stretches.stretch_table({"A": run}, [0, 2000, 4000, 6000], window=1000)
    assert lines[0] == "| Steps | A: best success | final distance | goals along the maze | goals reached |"
    assert lines[2:] == ["| 0k-2k | 0.5 | 2.0-3.0 | 0-50 % | 3 of 4 (50-100 %) |",
                         "| 2k-4k | 1.0 | 1.0-4.0 | 100 % | 2 of 4 (0-100 %) |",
                         "| 4k-6k | - | - | - | - |"]
