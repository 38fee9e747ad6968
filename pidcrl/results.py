"""Every report of the results document, regenerated from kept run directories (``pidcrl results``).

A manifest (TOML, ``docs/results/manifest.toml`` in this repository) lists the comparisons the
document shows, each one ``pidcrl report`` command written as data::

    root = "../.."                 # the folder the paths below are relative to, from the manifest's own
    markdown = "docs/results.md"   # the document whose result blocks are rewritten

    [[comparison]]
    id = "umaze-current"           # the document's block <!-- results:umaze-current --> ... <!-- /results:umaze-current -->
    title = "PointUMaze, 40k steps"
    out = "docs/results/umaze/comparison-ref"
    compare = [["PIDCRL, averaging", "OUTPACE"]]       # optional, rank tests
    goal_window = 10000            # optional, the curriculum-goal table's window in steps (default: picked)
    [comparison.groups]                                # label -> run directories (a list, or one comma-separated string)
    "OUTPACE" = ["docs/results/umaze/runs/outpace-ref", "docs/results/umaze/runs/outpace-fast"]
    [comparison.references]                            # optional, label -> glob of reference CSVs
    "PIDCRL averaging (reference implementation)" = "docs/results/reference/umaze__mean__*.csv"

    [[table1]]                     # optional, rows of the combined Table I (block <!-- results:table1 -->)
    maze = "PointUMaze"
    comparison = "umaze-current"   # optional: without it the row says "not run" beside the paper's figure
    label = "OUTPACE"              # a group or reference label of that comparison
    paper = "OUTPACE"              # optional, the paper's figure beside it (a method of PAPER_TABLE_I)

:func:`write_results` calls :func:`pidcrl.report.write_report` for every comparison (figures and
``report.md`` in its ``out`` folder), then replaces the text between each pair of markers in the
document by that comparison's tables (:func:`pidcrl.report.report_tables`); text outside the
markers is left as it is. This module sits above :mod:`pidcrl.report` and reads run directories
only."""

from __future__ import annotations

import glob
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pidcrl.report import find_runs, report_tables, seed_cell, steps_to_success, write_report

__all__ = ["PAPER_TABLE_I", "Comparison", "Manifest", "ResultsError", "load_manifest", "table1", "update_markdown",
           "write_results"]

#: The paper's Table I: steps (rounded) to success rate 1.0, mean and std over 5 runs; PIDCRL with
#: averaging on PointUMaze and PointNMaze and the Q-function selector on PointSpiralMaze. The paper
#: lists a method on a maze only where all 5 of its runs reached 1.0 within 1e6 steps: of the other
#: baselines only HGG on PointUMaze (and GRADIENT, which pidcrl does not implement).
PAPER_TABLE_I: dict[tuple[str, str], tuple[int, int]] = {
    ("PointUMaze", "PIDCRL"): (25_400, 1_020),
    ("PointNMaze", "PIDCRL"): (87_625, 21_702),
    ("PointSpiralMaze", "PIDCRL"): (234_125, 23_089),
    ("PointUMaze", "OUTPACE"): (29_800, 4_166),
    ("PointNMaze", "OUTPACE"): (113_333, 24_267),
    ("PointSpiralMaze", "OUTPACE"): (396_875, 111_451),
    ("PointUMaze", "HGG"): (48_750, 24_314),
}

TABLE1_ID = "table1"
_MARKER = re.compile(r"^<!-- (/?)results:([^ ]*) -->[ \t]*$", re.MULTILINE)
_COMPARISON_KEYS = {"id", "title", "out", "groups", "references", "compare", "goal_window"}
_TABLE1_KEYS = {"maze", "comparison", "label", "paper"}


class ResultsError(ValueError):
    """A manifest or a document that ``pidcrl results`` cannot use; the message names the fix."""


@dataclass(frozen=True)
class Comparison:
    """One ``pidcrl report`` of the manifest, its paths resolved against the manifest's root."""

    id: str
    title: str
    out: Path
    groups: dict[str, list[Path]]
    references: dict[str, str] = field(default_factory=dict)
    compare: list[tuple[str, str]] = field(default_factory=list)
    goal_window: int | None = None


@dataclass(frozen=True)
class Manifest:
    """A parsed manifest: its comparisons by id, the document to update and the Table I rows."""

    path: Path
    root: Path
    markdown: Path | None
    comparisons: dict[str, Comparison]
    table1: list[dict[str, str]]


def _paths(value, root: Path) -> list[Path]:
    items = value.split(",") if isinstance(value, str) else list(value)
    return [root / item.strip() for item in items]


def load_manifest(path: str | Path) -> Manifest:
    """Reads a manifest (see the module docstring) and checks it against the files it names.

    Args:
        path: The TOML file.

    Returns:
        The manifest, with every path resolved against its ``root``.

    Raises:
        ResultsError: The file is missing or malformed, an id repeats, a run directory is missing
            or holds no ``eval.csv``, a reference glob matches nothing, or a ``compare`` pair or a
            Table I row names a label or comparison that is not there.
    """
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"no manifest at {path}; pass the path of one (pidcrl results MANIFEST)")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ResultsError(f"{path} is not valid TOML ({err}); fix the file") from None
    root = (path.parent / data.get("root", ".")).resolve()
    where = f"manifest {path}"
    for key in ("comparison", TABLE1_ID):
        if not isinstance(data.get(key, []), list) or not all(isinstance(e, dict) for e in data.get(key, [])):
            raise ResultsError(f"{where}: {key} must be a list of tables; write each entry as [[{key}]]")
    comparisons: dict[str, Comparison] = {}
    for n, entry in enumerate(data.get("comparison", []), 1):
        cid = entry.get("id")
        if not cid or not isinstance(cid, str) or " " in cid:
            raise ResultsError(f"{where}: comparison {n} needs an id without spaces (id = \"...\")")
        if cid in comparisons or cid == TABLE1_ID:
            raise ResultsError(f"{where}: the id {cid!r} is used twice (or is the reserved {TABLE1_ID!r}); "
                               "give the comparison another id")
        unknown = set(entry) - _COMPARISON_KEYS
        if unknown:
            raise ResultsError(f"{where}: comparison {cid!r} has unknown keys {sorted(unknown)}; "
                               f"use only {sorted(_COMPARISON_KEYS)}")
        if not entry.get("out") or not entry.get("groups"):
            raise ResultsError(f"{where}: comparison {cid!r} needs an out folder and at least one group "
                               "([comparison.groups] label = \"run directory\")")
        groups = {label: _paths(dirs, root) for label, dirs in entry["groups"].items()}
        for label, dirs in groups.items():
            for d in dirs:
                if not d.is_dir():
                    raise ResultsError(f"{where}: comparison {cid!r}, group {label!r}: no directory {d}; "
                                       "fix the path in the manifest, or remove the group")
                if not find_runs(d):
                    raise ResultsError(f"{where}: comparison {cid!r}, group {label!r}: {d} holds no eval.csv "
                                       "(neither a run directory nor a folder of them); fix the path in the manifest")
        references = {label: str(root / pattern) for label, pattern in entry.get("references", {}).items()}
        for label, pattern in references.items():
            if not glob.glob(pattern):
                raise ResultsError(f"{where}: comparison {cid!r}, reference {label!r}: nothing matches {pattern}; "
                                   "fix the glob in the manifest, or remove the reference")
        labels = list(groups) + list(references)
        compare = [tuple(pair) for pair in entry.get("compare", [])]
        for pair in compare:
            if len(pair) != 2 or any(x not in labels for x in pair):
                raise ResultsError(f"{where}: comparison {cid!r}: compare {list(pair)} must be two of its labels "
                                   f"({', '.join(labels)}); fix the pair")
        goal_window = entry.get("goal_window")
        if goal_window is not None and (not isinstance(goal_window, int) or isinstance(goal_window, bool)
                                        or goal_window <= 0):
            raise ResultsError(f"{where}: comparison {cid!r}: goal_window must be a positive whole number of steps, "
                               f"not {goal_window!r}; fix it or remove it (then the report picks the width)")
        comparisons[cid] = Comparison(id=cid, title=entry.get("title", ""), out=root / entry["out"], groups=groups,
                                      references=references, compare=compare, goal_window=goal_window)
    rows = []
    for n, row in enumerate(data.get(TABLE1_ID, []), 1):
        unknown = set(row) - _TABLE1_KEYS
        if unknown or not all(row.get(k) for k in ("maze", "label")):
            raise ResultsError(f"{where}: Table I row {n} needs maze and label (and optionally comparison and "
                               f"paper), nothing else; fix the row")
        c = comparisons.get(row.get("comparison", ""))
        if "comparison" not in row:
            pass  # a method not run here: the row shows the paper's figure beside "not run"
        elif c is None:
            raise ResultsError(f"{where}: Table I row {n} names comparison {row['comparison']!r}, which the manifest "
                               f"does not have ({', '.join(comparisons)}); fix the id")
        elif row["label"] not in c.groups and row["label"] not in c.references:
            raise ResultsError(f"{where}: Table I row {n}: comparison {c.id!r} has no label {row['label']!r} "
                               f"({', '.join([*c.groups, *c.references])}); fix the label")
        if "paper" in row and (row["maze"], row["paper"]) not in PAPER_TABLE_I:
            raise ResultsError(f"{where}: Table I row {n}: the paper has no figure for {row['paper']!r} on "
                               f"{row['maze']!r}; use one of {sorted({m for _, m in PAPER_TABLE_I})} or drop paper")
        rows.append(dict(row))
    markdown = root / data["markdown"] if data.get("markdown") else None
    return Manifest(path=path, root=root, markdown=markdown, comparisons=comparisons, table1=rows)


def _steps(value: float) -> str:
    return f"{value:,.0f}"


def table1(manifest: Manifest) -> str:
    """The combined Table I as a markdown table.

    Args:
        manifest: A manifest with ``[[table1]]`` rows.

    Returns:
        One line per row: the steps to the first success 1.0 of that label's seeds (mean +- population
        std over the seeds that reach it, then how many of how many do; "-" where none does), per seed,
        and the paper's figure where the row names one.
    """
    lines = ["| maze | method | report | steps to the first success 1.0, mean +- std (seeds reaching it / seeds) "
             "| per seed | paper, Table I (5 runs) |", "|---|---|---|---|---|---|"]
    for row in manifest.table1:
        paper = PAPER_TABLE_I.get((row["maze"], row.get("paper", "")))
        paper = f"{_steps(paper[0])} +- {_steps(paper[1])}" if paper else ""
        if "comparison" not in row:
            lines.append(f"| {row['maze']} | {row['label']} | - | not run | | {paper} |")
            continue
        c = manifest.comparisons[row["comparison"]]
        paths = find_runs(c.groups[row["label"]] if row["label"] in c.groups else c.references[row["label"]])
        hits = [steps_to_success(p) for p in paths]
        reached = [h for h in hits if h is not None]
        if len(reached) > 1:
            measured = f"{_steps(np.mean(reached))} +- {_steps(np.std(reached))}"
        else:
            measured = _steps(reached[0]) if reached else "-"
        measured += f" ({len(reached)} / {len(hits)})"
        per_seed = ", ".join(seed_cell(p, h) for p, h in zip(paths, hits, strict=True))
        lines.append(f"| {row['maze']} | {row['label']} | {c.id} | {measured} | {per_seed} | {paper} |")
    return "\n".join(lines)


def update_markdown(text: str, blocks: dict[str, str], *, name: str = "the document") -> str:
    """Replaces the text between ``<!-- results:ID -->`` and ``<!-- /results:ID -->`` (each on a line
    of its own) by ``blocks[ID]``, set off by blank lines; everything outside the markers stays.

    Args:
        text: The document.
        blocks: The new content of each block, by id.
        name: The document's name, for error messages.

    Returns:
        The new document (the same text when the blocks already hold this content).

    Raises:
        ResultsError: A marker names an id that ``blocks`` does not have, or a block is not closed
            (or closed without being opened).
    """
    out, pos, open_id, open_end = [], 0, None, 0
    for m in _MARKER.finditer(text):
        closing, mid = m.group(1) == "/", m.group(2)
        line = text.count("\n", 0, m.start()) + 1
        if not closing:
            if open_id is not None:
                raise ResultsError(f"{name}, line {line}: <!-- results:{mid} --> opens inside the block "
                                   f"{open_id!r}; add <!-- /results:{open_id} --> before it")
            if mid not in blocks:
                raise ResultsError(f"{name}, line {line}: the marker <!-- results:{mid} --> names no comparison "
                                   f"of the manifest ({', '.join(blocks)}); "
                                   + ("add [[table1]] rows" if mid == TABLE1_ID else
                                      f"add a [[comparison]] with id = \"{mid}\"")
                                   + " to the manifest, or fix or remove the marker")
            out.append(text[pos:m.end()])
            open_id, open_end = mid, m.end()
        else:
            if open_id != mid:
                raise ResultsError(f"{name}, line {line}: <!-- /results:{mid} --> closes a block that is not open; "
                                   f"add <!-- results:{mid} --> before it, or remove it")
            out.append("\n\n" + blocks[mid].strip("\n") + "\n\n")
            pos, open_id = m.start(), None
    if open_id is not None:
        line = text.count("\n", 0, open_end) + 1
        raise ResultsError(f"{name}, line {line}: the block <!-- results:{open_id} --> is not closed; add "
                           f"<!-- /results:{open_id} --> on a line after it")
    out.append(text[pos:])
    return "".join(out)


def write_results(manifest: str | Path | Manifest, *, markdown: str | Path | None = None) -> list[Path]:
    """Regenerates every comparison of a manifest and the document's result blocks.

    Args:
        manifest: The manifest file (or one already loaded with :func:`load_manifest`).
        markdown: The document to update, instead of the manifest's ``markdown``; with neither,
            only the report folders are written.

    Returns:
        The files written: each comparison's ``report.md`` (its figures beside it), then the
        document if it changed.

    Raises:
        ResultsError: See :func:`load_manifest` and :func:`update_markdown`; the document is
            checked before any report is written.
    """
    m = manifest if isinstance(manifest, Manifest) else load_manifest(manifest)
    doc = Path(markdown) if markdown is not None else m.markdown
    if doc is not None and not doc.is_file():
        raise ResultsError(f"no document at {doc}; fix markdown in {m.path} (or pass --markdown)")
    ids = {**dict.fromkeys(m.comparisons, ""), **({TABLE1_ID: ""} if m.table1 else {})}
    text = doc.read_text() if doc is not None else ""
    update_markdown(text, ids, name=str(doc))  # the markers are checked before anything is written
    written, blocks = [], {}
    for c in m.comparisons.values():
        report = write_report({label: list(map(str, dirs)) for label, dirs in c.groups.items()}, c.out,
                              title=c.title, references=c.references, compare=c.compare,
                              goal_window=c.goal_window)
        blocks[c.id] = report_tables(report)
        written.append(report)
    if m.table1:
        blocks[TABLE1_ID] = table1(m)
    if doc is not None:
        new = update_markdown(text, blocks, name=str(doc))
        if new != text:
            doc.write_text(new)
            written.append(doc)
    return written
