"""The docs date their figures by calendar date, commit and CPU, never by a work period a
reader cannot see."""

import re
from pathlib import Path

ROOT = Path(__file__).parents[1]


def test_no_figure_is_dated_by_a_work_period():
    files = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md"), *(ROOT / "benchmarks").glob("*.py"),
             *(ROOT / "pidcrl").rglob("*.py")]
    hits = [f"{path.relative_to(ROOT)}:{n}: {line.strip()}" for path in files
            for n, line in enumerate(path.read_text().splitlines(), 1)
            if re.search(r"\bsessions?\b", line, re.IGNORECASE)]
    assert not hits, "\n".join(hits)


def test_learner_sections_name_date_commit_and_cpu():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    for heading in ("### 1c.", "### 1d."):
        section = text[text.index(heading):].split("\n### ", 1)[0]
        first_paragraph = section.split("\n\n")[1]
        assert re.search(r"\b20\d\d-\d\d-\d\d\b", section.splitlines()[0]), heading  # the heading's date
        assert re.search(r"\bcommit [0-9a-f]{7}\b", first_paragraph), heading
        assert "Intel(R) Xeon(R) Processor" in first_paragraph and "native bf16" in first_paragraph, heading


def test_the_readme_results_match_table_one():
    """Every 'mean +- std (seeds / seeds)' figure of the README's results table is a Table I cell
    of docs/results.md, which ``pidcrl results`` regenerates from the run directories."""
    readme = (ROOT / "README.md").read_text()
    glance = readme.split("### Results at a glance", 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]
    results = (ROOT / "docs" / "results.md").read_text()
    table_one = results.split("<!-- results:table1 -->", 1)[1].split("<!-- /results:table1 -->", 1)[0]
    figures = re.findall(r"\d[\d,]* \+- [\d,]+ \(\d+ / \d+\)", glance)
    assert len(figures) >= 8, figures
    missing = [figure for figure in figures if figure not in table_one]
    assert not missing, missing
