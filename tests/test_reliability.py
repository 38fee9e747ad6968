"""Issues 7 and 16: resume after a kill, checkpoint fallback, numerical guards, determinism, bad
input that gets one clear error and changes no file, every numeric config key checked, and a
failed start that writes nothing."""

import dataclasses
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from pidcrl.checkpoint import CheckpointError
from pidcrl.cli import main
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.dataset import DatasetError, TrajectoryRecorder, load_trajectories
from pidcrl.envs.point_maze import PointMazeEnv
from pidcrl.hardware import code_commit
from pidcrl.mazes import get_maze
from pidcrl.palette.model import PaletteCheckpointError, PaletteConfig, load_palette
from pidcrl.train import TrainingDivergedError, load_run_checkpoint, train

ROOT = Path(__file__).parents[1]

# A short OUTPACE run that records its dataset: every stateful part (both buffers, AIM, the
# curriculum's generator, the random-walk goals, the dataset) takes part in the resume.
RUN = ["total_steps=900", "eval_every=100", "eval_episodes=2", "agent.init_random_frames=200",
       "agent.hidden=32,32", "agent.batch_size=32", "agent.buffer_size=500", "aim.every_frames=100",
       "aim.updates=2", "aim.batch_size=32", "aim.buffer_size=300", "checkpoint_every=300", "num_threads=1",
       "curriculum=outpace", "outpace.refresh_every=2", "record=true"]


def run_config(*extra) -> TrainConfig:
    return apply_overrides(TrainConfig(), RUN + list(extra))


def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` with its hash: equal snapshots = nothing changed."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def curves(run: Path) -> dict:
    """What must match between an interrupted-and-resumed run and an uninterrupted one, byte for
    byte (line ends included: a resume rewrites the rows it keeps)."""
    evals = []
    for line in (run / "eval.csv").read_bytes().split(b"\n"):
        row = line.rstrip(b"\r")
        evals.append(row.rsplit(b",", 1)[0] + line[len(row):])  # minus the wall time, with the line's end
    logs = {str(p.relative_to(run)): p.read_bytes() for p in sorted((run / "logs").rglob("*.csv"))}
    return {"eval": evals, "curriculum": (run / "curriculum.csv").read_bytes(),
            "dataset": (run / "dataset" / "episodes.bin").read_bytes(), "logs": logs}


STOPPER = textwrap.dedent("""
    import os, signal, sys
    import pidcrl.train as t
    from pidcrl.cli import main
    run_dir, stop_at, sig, overrides = sys.argv[1], int(sys.argv[2]), getattr(signal, sys.argv[3]), sys.argv[4:]
    write_rows = t.append_rows
    def write_and_maybe_stop(path, rows, *, mode="a"):
        rows = list(rows)
        write_rows(path, rows, mode=mode)
        if path.name == "eval.csv" and rows and rows[-1][0] == stop_at:
            os.kill(os.getpid(), sig)  # mid-run, after rows the checkpoint does not hold
    t.append_rows = write_and_maybe_stop
    sys.exit(main(["train", "--out", run_dir, "--no-progress", *[a for o in overrides for a in ("--set", o)]]))
""")


def stopped_run(run: Path, at: int, sig: str) -> subprocess.CompletedProcess:
    """``pidcrl train`` of :data:`RUN` into ``run``, sent ``sig`` right after its evaluation row at
    step ``at`` (:data:`STOPPER`)."""
    return subprocess.run([sys.executable, "-c", STOPPER, str(run), str(at), sig, *RUN], capture_output=True,
                          text=True, cwd=ROOT)


def test_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
    reference = tmp_path / "reference"
    train(run_config(), reference, progress=False)

    killed = tmp_path / "killed"
    proc = stopped_run(killed, 500, "SIGKILL")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert load_run_checkpoint(killed)["step"] == 300
    assert "500," in (killed / "eval.csv").read_text()  # rows past the checkpoint were written...

    train(run_config(), killed, resume=True, progress=False)
    assert curves(killed) == curves(reference)  # ...and dropped: the curves are equal bit for bit
    a, b = (torch.load(r / "checkpoint.pt", weights_only=False) for r in (reference, killed))
    for key in ("sac_loss", "aim_loss"):
        for name, value in a[key].items():
            torch.testing.assert_close(b[key][name], value, rtol=0, atol=0)
    assert load_trajectories(killed / "dataset").batch_size == (9,)


def test_sigterm_unwinds_the_run_frees_its_directory_and_resume_finishes_it(tmp_path):
    """``kill PID`` on ``pidcrl train``: the run stops as on Ctrl-C (exit 130, one line naming the
    fix, no traceback), its lock goes, and ``--resume`` continues it from its last checkpoint."""
    from pidcrl.run_state import LOCK, lock_holder

    run = tmp_path / "run"
    proc = stopped_run(run, 500, "SIGTERM")
    assert proc.returncode == 130, proc.stderr[-2000:]
    assert "interrupted: a run stopped here keeps its last checkpoint" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (run / LOCK).exists() and lock_holder(run) is None
    assert load_run_checkpoint(run)["step"] == 300 and not (run / "summary.json").exists()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    steps = [line.split(",")[0] for line in (run / "eval.csv").read_text().splitlines()[1:]]
    assert steps == [str(s) for s in range(100, 1000, 100)]
    assert json.loads((run / "summary.json").read_text())["stopped"] == "step budget"


def test_sigterm_as_interrupt_only_in_the_main_thread_and_restores_the_default():
    import threading
    import time

    from pidcrl.run_state import sigterm_as_interrupt

    with sigterm_as_interrupt():
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises at once
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    seen = []

    def elsewhere():
        with sigterm_as_interrupt():
            seen.append(signal.getsignal(signal.SIGTERM))

    t = threading.Thread(target=elsewhere)
    t.start()
    t.join()
    assert seen == [signal.SIG_DFL]
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a handler the caller set is kept
    try:
        with sigterm_as_interrupt():
            assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


# the meta-NML classifier's parameters and optimiser state carry over between OUTPACE refreshes
CLASSIFIERS = {"kernel": [], "meta_nml": ["outpace.classifier=meta_nml", "outpace.nml_hidden=16,16", "outpace.nml_epochs=8"]}


@pytest.mark.parametrize("classifier", sorted(CLASSIFIERS))
def test_resume_extends_a_finished_run_like_one_long_run(tmp_path, classifier):
    extra = CLASSIFIERS[classifier]
    train(run_config("total_steps=600", *extra), tmp_path / "short", progress=False)
    train(run_config(*extra), tmp_path / "short", resume=True, progress=False)
    train(run_config(*extra), tmp_path / "long", progress=False)
    assert curves(tmp_path / "short") == curves(tmp_path / "long")
    # the summary names the code of each stretch of the run, taken when the stretch started
    summary = json.loads((tmp_path / "short" / "summary.json").read_text())
    loaded = code_commit()
    assert summary["code"] == [{"from_step": 0, **loaded}, {"from_step": 600, **loaded}]
    assert {k: summary["finished_on"][k] for k in loaded} == loaded


def _code_commit_of_a_copy(hardware: Path) -> dict:
    """``code_commit`` of a copy of pidcrl/hardware.py at ``hardware``, imported from there."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("hardware_copy", hardware)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.code_commit()


def test_code_commit_names_pidcrls_own_checkout_only(tmp_path):
    import pidcrl.hardware

    def git(*args, cwd=tmp_path):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, check=True,
                              capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    for folder in ("pidcrl", "site-packages/pidcrl"):  # a checkout of pidcrl; a copy installed in another repository
        (tmp_path / folder).mkdir(parents=True)
        shutil.copy(pidcrl.hardware.__file__, tmp_path / folder / "hardware.py")
    git("add", "pidcrl")
    git("commit", "-qm", "c")
    head = git("rev-parse", "HEAD")
    assert _code_commit_of_a_copy(tmp_path / "pidcrl" / "hardware.py") == {"pidcrl_commit": head,
                                                                         "pidcrl_modified": False}
    assert _code_commit_of_a_copy(tmp_path / "site-packages" / "pidcrl" / "hardware.py") == {
        "pidcrl_commit": None, "pidcrl_modified": None}
    with open(tmp_path / "pidcrl" / "hardware.py", "a") as f:
        f.write("# changed\n")
    assert _code_commit_of_a_copy(tmp_path / "pidcrl" / "hardware.py")["pidcrl_modified"] is True
    # this process's answer: the commit of the checkout it runs from (CI: a clean clone)
    if code_commit()["pidcrl_commit"] is not None:
        package = Path(pidcrl.hardware.__file__).resolve().parent
        assert code_commit()["pidcrl_commit"] == git("rev-parse", "HEAD", cwd=package)


def test_truncated_checkpoint_falls_back_to_the_previous_one(tmp_path):
    run = tmp_path / "run"
    train(run_config("total_steps=600"), run, progress=False)
    assert load_run_checkpoint(run)["step"] == 600
    newest = run / "checkpoint.pt"
    newest.write_bytes(newest.read_bytes()[:1000])  # a torn copy, a full disk
    with pytest.warns(UserWarning, match=r"truncated.*resuming from checkpoint.prev.pt \(step 300\)"):
        assert load_run_checkpoint(run)["step"] == 300
    (run / "checkpoint.prev.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="nothing to resume.*--overwrite"):
        load_run_checkpoint(run)


def test_resume_with_another_config_is_refused_and_changes_nothing(tmp_path):
    run = tmp_path / "run"
    train(run_config("total_steps=300"), run, progress=False)
    before = snapshot(run)
    with pytest.raises(ConfigError, match=r"differs from the run's.*\(agent\).*only the step budget"):
        train(run_config("agent.lr=0.1"), run, resume=True, progress=False)
    with pytest.raises(CheckpointError, match="no run to resume"):
        train(run_config(), tmp_path / "empty", resume=True, progress=False)
    assert snapshot(run) == before


def test_resume_ignores_the_settings_of_curricula_the_run_does_not_use(tmp_path):
    # a recipe that changes a PIDCRL default (as pidcrl.project_to_free did) must not strand OUTPACE runs
    run = tmp_path / "run"
    train(run_config("total_steps=300", "curriculum=outpace"), run, progress=False)
    train(run_config("total_steps=600", "curriculum=outpace", "pidcrl.k=4"), run, resume=True,
          progress=False)
    assert load_run_checkpoint(run)["step"] == 600
    with pytest.raises(ConfigError, match=r"differs from the run's.*\(outpace\)"):  # its own section still counts
        train(run_config("total_steps=900", "curriculum=outpace", "outpace.top_k=5"), run, resume=True, progress=False)
    with pytest.raises(ConfigError, match=r"differs from the run's.*\(curriculum, outpace, pidcrl\)"):  # all of them
        train(run_config("total_steps=900", "curriculum=none", "outpace.top_k=5"), run, resume=True, progress=False)


def test_non_finite_loss_stops_the_run_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    from pidcrl.agent import SACAgent

    update = SACAgent.update

    def poisoned(self, batch):
        out = update(self, batch)
        if self.num_updates > 350:  # after the checkpoint at step 300
            out["loss_qvalue"] = torch.tensor(float("nan"))
        return out

    monkeypatch.setattr(SACAgent, "update", poisoned)
    with pytest.raises(TrainingDivergedError, match=r"non-finite loss_qvalue at step \d+.*checkpoint.pt.*--resume"):
        train(run_config(), run, progress=False)
    assert load_run_checkpoint(run)["step"] == 300


def test_same_seed_same_curve_bitwise(tmp_path):
    train(run_config("total_steps=400"), tmp_path / "a", progress=False)
    train(run_config("total_steps=400"), tmp_path / "b", progress=False)
    assert curves(tmp_path / "a") == curves(tmp_path / "b")


# ---------------------------------------------------------------- bad input, nothing changed
@pytest.fixture(scope="module")
def existing_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("existing") / "run"
    train(run_config("total_steps=200", "record=false", "curriculum=none"), run, progress=False)
    return run


def _palette_checkpoint(tmp_path: Path, maze: str) -> Path:
    from pidcrl.palette.model import Palette

    cfg = apply_overrides(PaletteConfig(), ["resolution=16", "unet.base_channels=8", "unet.channel_mult=1,2",
                                            "unet.groups=4", "unet.attention_heads=2"])
    path = tmp_path / f"{maze}.pt"
    Palette(get_maze(maze), cfg).save(path)
    return path


BAD_INPUTS = {
    "unknown maze": (lambda run: main(["train", "--maze", "PointUmaze", "--out", str(run)]),
                     "unknown maze 'PointUmaze'.*Did you mean 'PointUMaze'"),
    "mistyped key": (lambda run: main(["train", "--out", str(run), "--set", "agent.batchsize=3"]),
                     "Did you mean 'agent.batch_size'"),
    "negative steps": (lambda run: main(["train", "--out", str(run), "--steps", "-5"]),
                       "total_steps must be an integer >= 1, got -5"),
    "k = 0": (lambda run: main(["train", "--out", str(run), "--set", "curriculum=pidcrl", "--set", "pidcrl.k=0"]),
              "pidcrl.k must be an integer >= 1, got 0"),
    "kappa <= 0": (lambda run: dataclasses.replace(get_maze("PointUMaze"), distance_threshold=0.0),
                   "distance_threshold .*kappa.* must be positive"),
    "image size": (lambda run: apply_overrides(PaletteConfig(), ["resolution=30"]).validate(),
                   "resolution=30 must be a positive multiple of 8.*try 32"),
    "goal in a wall": (lambda run: PointMazeEnv("PointUMaze").reset(options={"goal": (2.0, 4.0)}),
                       r"goal \(2, 4\) is inside a wall of PointUMaze.*free space"),
    "goal out of bounds": (lambda run: PointMazeEnv("PointUMaze").reset(options={"goal": (50.0, 0.0)}),
                           r"goal \(50, 0\) is outside the goal bounds"),
    "existing run": (lambda run: main(["train", "--out", str(run), "--steps", "200"]),
                     "already holds a run.*--resume.*--overwrite"),
    "resume nothing": (lambda run: main(["train", "--resume", str(run / "missing")]), "no run to resume"),
    "negative lr": (lambda run: main(["train", "--out", str(run), "--set", "agent.lr=-1"]),
                    r"agent.lr must be a finite number > 0, got -1.0; set agent.lr="),
    "nan lr": (lambda run: main(["train", "--out", str(run), "--set", "agent.lr=nan"]),
               r"agent.lr must be a finite number > 0, got nan"),
    "negative seed": (lambda run: main(["train", "--out", str(run), "--seed", "-3"]),
                      r"seed must be an integer in \[0, 4294967295\], got -3"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_gets_one_clear_error_and_changes_nothing(case, existing_run, capsys):
    call, message = BAD_INPUTS[case]
    before = snapshot(existing_run)
    try:
        result = call(existing_run)
    except (ConfigError, ValueError, CheckpointError) as err:
        text = str(err)
    else:
        assert result == 2, f"{case}: no error"
        text = capsys.readouterr().err
        assert text.count("error:") == 1
    assert re.search(message, text), text
    assert snapshot(existing_run) == before


def _numeric_keys(cfg, prefix=""):
    """``(key, value)`` of every numeric field of a nested config (tuples of numbers included)."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _numeric_keys(value, prefix + f.name + ".")
        elif isinstance(value, (int, float, tuple)) and not isinstance(value, bool):
            if not isinstance(value, tuple) or (value and all(isinstance(v, (int, float)) for v in value)):
                yield prefix + f.name, value


def _set(cfg, key, value):
    *path, leaf = key.split(".")
    for part in path:
        cfg = getattr(cfg, part)
    setattr(cfg, leaf, value)


@pytest.mark.parametrize("make", [TrainConfig, PaletteConfig], ids=["TrainConfig", "PaletteConfig"])
def test_every_numeric_key_is_checked_when_the_config_is_loaded(make):
    """A non-finite number, or a fraction where an integer belongs, in any numeric key of any
    config is refused by ``validate`` with one message naming that key."""
    keys = dict(_numeric_keys(make()))
    assert len(keys) > 20
    for key, default in keys.items():
        element = default[0] if isinstance(default, tuple) else default
        bad = 1.5 if isinstance(element, int) else float("nan")
        cfg = make()
        _set(cfg, key, (bad,) * len(default) if isinstance(default, tuple) else bad)
        with pytest.raises(ConfigError) as err:
            cfg.validate()
        assert str(err.value).startswith(f"{key} must be"), (key, str(err.value))
        assert ("integer" if isinstance(element, int) else "finite") in str(err.value), (key, str(err.value))


def test_numeric_ranges_are_checked_with_the_accepted_range_in_the_message():
    cases = {"agent.lr=-1": r"agent.lr must be a finite number > 0, got -1.0; set agent.lr=<a number > 0>",
             "seed=-3": r"seed must be an integer in \[0, 4294967295\], got -3",
             "seed=4294967296": r"seed must be an integer in \[0, 4294967295\], got 4294967296",
             "agent.her_ratio=1.5": r"agent.her_ratio must be a finite number in \[0, 1\], got 1.5",
             "agent.hidden=256,0": r"agent.hidden must be integers >= 1, got \(256, 0\); set agent.hidden=<integers >= 1, comma-separated>",
             "outpace.bandwidth=0": r"outpace.bandwidth must be a finite number > 0, got 0.0",
             "aim.lr=inf": r"aim.lr must be a finite number > 0, got inf"}
    for override, message in cases.items():
        with pytest.raises(ConfigError, match=message):
            apply_overrides(TrainConfig(), [override]).validate()
    assert TrainConfig(seed=2**32 - 1).validate().seed == 2**32 - 1
    with pytest.raises(ConfigError, match=r"unet.dropout must be a finite number in \[0, 1\), got 1.0"):
        apply_overrides(PaletteConfig(), ["unet.dropout=1"]).validate()


def test_bad_checkpoints_and_datasets_are_refused(tmp_path):
    spec = get_maze("PointUMaze")
    other = _palette_checkpoint(tmp_path, "PointNMaze")
    before = snapshot(tmp_path)
    with pytest.raises(PaletteCheckpointError, match="trained on PointNMaze, not on PointUMaze.*pidcrl palette train"):
        load_palette(other, spec=spec)
    with pytest.raises(PaletteCheckpointError, match="missing.pt does not exist; check the path or train first"):
        load_palette(tmp_path / "missing.pt", spec=spec)
    assert snapshot(tmp_path) == before
    torn = tmp_path / "torn.pt"
    torn.write_bytes(other.read_bytes()[:500])
    before = snapshot(tmp_path)
    with pytest.raises(PaletteCheckpointError, match="torn.pt is unreadable.*probably truncated: use an earlier checkpoint"):
        load_palette(torn, spec=spec)
    assert snapshot(tmp_path) == before
    TrajectoryRecorder(tmp_path / "d", maze="PointUMaze", seed=0, horizon=5).close()
    meta = tmp_path / "d" / "meta.json"
    meta.write_text(meta.read_text().replace('"schema_version": 1', '"schema_version": 99'))
    before = snapshot(tmp_path)
    with pytest.raises(DatasetError, match="schema version 99.*re-record"):
        load_trajectories(tmp_path / "d")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("phase, handled", [("none", True), ("sweep", False)])
def test_a_recipe_phase_stops_on_sigterm_with_the_resume_hint(phase, handled, tmp_path, capsys, monkeypatch):
    """A recipe's phases take SIGTERM as Ctrl-C (exit 130 with the hint); a sweep's parent keeps
    the default action (unwinding it would wait for its workers' runs)."""
    sys.path.insert(0, str(ROOT / "recipes"))
    import point_umaze
    import pidcrl.recipe

    def stopped(*args, **kwargs):
        assert (signal.getsignal(signal.SIGTERM) != signal.SIG_DFL) == handled
        raise KeyboardInterrupt

    monkeypatch.setattr(pidcrl.recipe, "_run_phase", stopped)
    with pytest.raises(SystemExit) as stop:
        pidcrl.recipe.run_recipe(point_umaze.RECIPE, [phase, "--out", str(tmp_path), "--no-progress"])
    assert stop.value.code == 130 and "continue it with the same command and --resume" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_recipe_resume_continues_an_interrupted_run(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "recipes"))
    import point_umaze
    from pidcrl.recipe import run_recipe

    argv = ["none", "--steps", "600", "--out", str(tmp_path), "--no-progress"]
    for item in RUN[1:]:
        if not item.startswith(("curriculum", "outpace", "record")):
            argv += ["--set", item]
    run_recipe(point_umaze.RECIPE, argv)
    run = tmp_path / "none" / "seed0"
    reference = curves_without_dataset(run)
    # pretend the run died right after its step-300 checkpoint
    os.replace(run / "checkpoint.prev.pt", run / "checkpoint.pt")
    (run / "summary.json").unlink()
    with pytest.raises(SystemExit):  # a plain second call refuses
        run_recipe(point_umaze.RECIPE, argv)
    assert "already holds a run; choose another output directory, pass --resume" in capsys.readouterr().err
    run_recipe(point_umaze.RECIPE, argv + ["--resume"])
    assert curves_without_dataset(run) == reference
    assert json.loads((run / "summary.json").read_text())["steps"] == 600
    # a run that died before its first checkpoint starts again under --resume, as the help says
    for name in ("checkpoint.pt", "checkpoint.prev.pt", "summary.json"):
        (run / name).unlink()
    run_recipe(point_umaze.RECIPE, argv + ["--resume"])
    assert curves_without_dataset(run) == reference
    # a finished run without a checkpoint is not replaced
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        (run / name).unlink()
    with pytest.raises(SystemExit):
        run_recipe(point_umaze.RECIPE, argv + ["--resume"])
    assert "holds a finished run and no checkpoint to continue it from" in capsys.readouterr().err
    assert curves_without_dataset(run) == reference


def curves_without_dataset(run: Path) -> dict:
    evals = [line.rsplit(",", 1)[0] for line in (run / "eval.csv").read_text().splitlines()]
    return {"eval": evals, "curriculum": (run / "curriculum.csv").read_text()}


def test_pidcrl_run_resumes_like_one_long_run(tmp_path):
    """PIDCRL's inpainting and selection generators, and the candidates its random walks centre
    on, are part of the checkpoint."""
    extra = ["curriculum=pidcrl", "record=false", "pidcrl.k=4", "checkpoint_every=200",
             "random_walk_anchor=candidates", "random_walk_resample_on_reach=true", "random_walk_buffer=0.2"]
    train(run_config("total_steps=200", *extra), tmp_path / "short", progress=False)
    train(run_config("total_steps=400", *extra), tmp_path / "short", resume=True, progress=False)
    train(run_config("total_steps=400", *extra), tmp_path / "long", progress=False)
    assert curves_without_dataset(tmp_path / "short") == curves_without_dataset(tmp_path / "long")


# The baselines of issue 20, small enough to cycle (HGG), refit (ALP-GMM), train the ensemble
# (VDS, on the SAC batches after step 200) and end GAN iterations (GoalGAN) within 400 steps.
BASELINES = {"hgg": ["hgg.episodes=2"],
             "alp_gmm": ["alp_gmm.fit_every=2", "alp_gmm.window=2", "alp_gmm.max_components=2"],
             "vds": ["vds.hidden=16,16", "vds.candidates=50", "vds.target_every=5"],
             "goal_gan": ["goal_gan.new_goals=1", "goal_gan.old_goals=1", "goal_gan.gan_iters=5",
                          "goal_gan.generator_hidden=16,16", "goal_gan.discriminator_hidden=16,16"]}


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_run_resumes_like_one_long_run_and_reports_its_goals(tmp_path, name):
    """Each baseline's state (pools, mixtures, ensemble and its optimiser, GAN) is part of the
    checkpoint; its goals reach ``curriculum.csv`` and the report's goal picture."""
    from pidcrl.report import write_report

    extra = [f"curriculum={name}", "record=false", "checkpoint_every=200", *BASELINES[name]]
    train(run_config("total_steps=200", *extra), tmp_path / "short", progress=False)
    train(run_config("total_steps=400", *extra), tmp_path / "short", resume=True, progress=False)
    train(run_config("total_steps=400", *extra), tmp_path / "long", progress=False)
    assert curves_without_dataset(tmp_path / "short") == curves_without_dataset(tmp_path / "long")
    rows = (tmp_path / "long" / "curriculum.csv").read_text().splitlines()[1:]
    goals = {tuple(r.split(",")[2:4]) for r in rows}
    assert len(rows) == 4 and len(goals) > 1  # every episode's goal, and the curriculum moved it
    write_report({name: tmp_path / "long"}, tmp_path / "report")
    assert (tmp_path / "report" / f"goals_{name}.png").stat().st_size > 0
    summary = json.loads((tmp_path / "long" / "summary.json").read_text())
    assert summary["curriculum_stats"]
    machine = summary["finished_on"]  # where the figures were measured
    assert machine["cpu"] and isinstance(machine["bf16_native"], bool) and machine["torch"] == torch.__version__


@pytest.mark.parametrize("maze", ["PointNMaze", "PointSpiralMaze"])
@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_runs_on_every_maze_with_goals_in_its_goal_space(tmp_path, name, maze):
    """``--set curriculum=<baseline>`` on the other two mazes (PointUMaze: the test above): every
    episode gets a goal inside that maze's goal space, and the curriculum moves it."""
    import numpy as np

    from pidcrl.mazes import get_maze

    extra = [f"maze={maze}", f"curriculum={name}", "record=false", "checkpoint_every=0", *BASELINES[name]]
    horizon = get_maze(maze).horizon
    train(run_config(f"total_steps={4 * horizon}", f"eval_every={4 * horizon}", f"agent.init_random_frames={2 * horizon}",
                     *extra), tmp_path / "run", progress=False)
    rows = [r.split(",") for r in (tmp_path / "run" / "curriculum.csv").read_text().splitlines()[1:]]
    goals = np.array([[float(r[2]), float(r[3])] for r in rows])
    spec = get_maze(maze)
    assert len(goals) == 4 and len({tuple(g) for g in goals}) > 1
    assert (goals >= np.asarray(spec.goal_low) - 1e-6).all() and (goals <= np.asarray(spec.goal_high) + 1e-6).all()


# ------------------------------------------- a failed start writes nothing (issue 16)
# A tiny PIDCRL run: two episodes, no updates, one evaluation episode, two candidates.
START = ["--steps", "200", "--no-progress"] + [a for item in (
    "eval_every=200", "eval_episodes=1", "agent.init_random_frames=200", "agent.hidden=32,32", "agent.batch_size=32",
    "agent.buffer_size=500", "aim.every_frames=100", "aim.updates=1", "aim.batch_size=32", "aim.buffer_size=300",
    "num_threads=1", "pidcrl.k=2") for a in ("--set", item)]


@pytest.fixture(scope="module")
def palettes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("palettes")
    umaze = _palette_checkpoint(folder, "PointUMaze")
    torn = folder / "torn.pt"
    torn.write_bytes(umaze.read_bytes()[:500])
    return {"umaze": umaze, "torn": torn, "missing": folder / "missing.pt"}


# name: (recipe, the bad start's extra arguments, the corrected command's, the message)
FAILED_STARTS = {
    "agent.lr=-1": ("point_umaze", ["--set", "agent.lr=-1"], [], r"agent.lr must be a finite number > 0, got -1.0"),
    "agent.lr=nan": ("point_umaze", ["--set", "agent.lr=nan"], [], r"agent.lr must be a finite number > 0, got nan"),
    "--seed -3": ("point_umaze", ["--seed", "-3"], [], r"seed must be an integer in \[0, 4294967295\], got -3"),
    "pidcrl.steps above the model's": ("point_umaze", ["--set", "pidcrl.steps=5000"], [],
                                       r"pidcrl.steps must be an integer in \[1, 1000\], got 5000"),
    "missing checkpoint": ("point_umaze", ["--checkpoint", "{missing}"], ["--checkpoint", "{umaze}"], "does not exist"),
    "unreadable checkpoint": ("point_umaze", ["--checkpoint", "{torn}"], ["--checkpoint", "{umaze}"],
                              "unreadable.*truncated"),
    # a maze registered for the test (``unshipped_maze``), with a model trained for it as the fix
    "maze without a shipped model": ("MediumTest", [], ["--checkpoint", "{unshipped}"],
                                     "ships no Palette checkpoint for MediumTest"),
}


@pytest.mark.parametrize("case", list(FAILED_STARTS))
def test_a_failed_start_writes_nothing_and_the_corrected_command_runs_in_its_dir(case, palettes, tmp_path, capsys,
                                                                                 unshipped_maze):
    import importlib

    from pidcrl.recipe import Recipe, run_recipe

    sys.path.insert(0, str(ROOT / "recipes"))
    name, bad, good, message = FAILED_STARTS[case]
    if name == unshipped_maze.name:
        recipe = Recipe(rl=TrainConfig(maze=name))
        palettes = dict(palettes, unshipped=_palette_checkpoint(tmp_path, name))
    else:
        recipe = importlib.import_module(name).RECIPE
    out = tmp_path / "x"
    argv = ["pidcrl", "--out", str(out)] + START
    with pytest.raises(SystemExit) as exit_:
        run_recipe(recipe, argv + [a.format(**palettes) for a in bad])
    text = capsys.readouterr().err
    assert exit_.value.code == 2 and text.count("error:") == 1 and "Traceback" not in text, text
    assert re.search(message, text), text
    assert not out.exists(), sorted(out.rglob("*"))  # not a file, not a folder
    (eval_csv,) = run_recipe(recipe, argv + [a.format(**palettes) for a in good])
    assert eval_csv.parent.parent.parent == out and (eval_csv.parent / "summary.json").is_file()


def test_a_failed_cli_start_leaves_its_directory_free(palettes, tmp_path, capsys):
    """``train()`` itself builds everything (here: loads the Palette checkpoint) before it writes."""
    out = tmp_path / "run"
    argv = ["train", "--out", str(out), "--set", "curriculum=pidcrl"] + START
    assert main(argv + ["--set", f"pidcrl.checkpoint={palettes['torn']}"]) == 2
    assert "truncated" in capsys.readouterr().err and not out.exists()
    assert main(argv + ["--set", f"pidcrl.checkpoint={palettes['umaze']}"]) == 0
    assert (out / "summary.json").is_file()


def test_overlapped_curriculum_gives_the_same_run(tmp_path):
    """The inpainting on its own thread during the updates: with the average selector (which reads
    no network) every goal and evaluation is that of the loop without overlap; with a selector
    that reads the critic and AIM (after the join) the run is still reproducible."""
    extra = ["curriculum=pidcrl", "record=false", "pidcrl.k=4", "total_steps=300", "checkpoint_every=0"]
    train(run_config(*extra, "pidcrl.selector=average"), tmp_path / "plain", progress=False)
    train(run_config(*extra, "pidcrl.selector=average", "overlap_curriculum=true"), tmp_path / "overlap", progress=False)
    assert curves_without_dataset(tmp_path / "plain") == curves_without_dataset(tmp_path / "overlap")
    summary = json.loads((tmp_path / "overlap" / "summary.json").read_text())
    assert summary["overlap_curriculum"] and summary["curriculum_stats"]["calls"] == 3
    for name in ("a", "b"):
        train(run_config(*extra, "pidcrl.selector=aim_q", "overlap_curriculum=true"), tmp_path / name, progress=False)
    assert curves_without_dataset(tmp_path / "a") == curves_without_dataset(tmp_path / "b")


def test_truncate_rows_after_keeps_the_header_and_line_ends(tmp_path):
    """A resume drops the rows past its checkpoint and leaves every other byte as it was."""
    from pidcrl.csvfiles import append_rows, truncate_rows_after

    path = tmp_path / "log.csv"
    append_rows(path, [["step", "value"]], mode="w")
    append_rows(path, [[100, 0.5], [200, 0.25], [300, 0.125]])
    whole = path.read_bytes()
    assert whole.count(b"\r\n") == 4  # csv's own line ends
    truncate_rows_after(path, 200)
    assert path.read_bytes() == b"step,value\r\n100,0.5\r\n200,0.25\r\n"
    truncate_rows_after(path, 200)  # nothing past the step: the file is left alone
    assert path.read_bytes() == b"step,value\r\n100,0.5\r\n200,0.25\r\n"
    truncate_rows_after(tmp_path / "missing.csv", 0)  # no file, nothing to do
    assert not (tmp_path / "missing.csv").exists()


def test_a_kept_copy_of_a_killed_run_resumes_elsewhere_like_an_uninterrupted_run(tmp_path, capsys):
    """``pidcrl keep``: a run directory copied as of its checkpoint (rows and dataset cut there, a
    row torn by the copy and the files of an earlier finish left out, no lock, no older checkpoint)
    is a record of that step and a run that ``--resume`` finishes like one that was never stopped;
    so is a copy of the rows beside an earlier copy's checkpoint (``--rows-only``); a finished run
    is copied as it ended; another run is not replaced unasked."""
    from pidcrl.run_state import LOCK

    reference = tmp_path / "reference"
    train(run_config(), reference, progress=False)
    killed = tmp_path / "killed"
    proc = stopped_run(killed, 700, "SIGKILL")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert (killed / LOCK).exists() and (killed / "checkpoint.prev.pt").exists()
    with (killed / "curriculum.csv").open("ab") as f:
        f.write(b"6")  # a row half written when the copy reads the file (its step, 6..., within the checkpoint's)
    shutil.copy(reference / "success.png", killed / "success.png")  # as if left by an earlier finish
    before = snapshot(killed)

    kept = tmp_path / "elsewhere" / "seed0"
    assert main(["keep", str(killed), str(kept)]) == 0
    assert f"kept {killed} at its step 600 in {kept}, with its checkpoint" in capsys.readouterr().out
    assert snapshot(killed) == before  # the source is only read
    assert not (kept / LOCK).exists() and not (kept / "checkpoint.prev.pt").exists()
    assert not (kept / "success.png").exists()
    assert (kept / "checkpoint.pt").read_bytes() == (killed / "checkpoint.pt").read_bytes()
    assert [line.split(",")[0] for line in (kept / "eval.csv").read_text().splitlines()[1:]] == \
        [str(s) for s in range(100, 700, 100)]
    assert (kept / "curriculum.csv").read_bytes().endswith(b"\r\n")
    assert max(int(line.split(",")[0]) for line in (kept / "curriculum.csv").read_text().splitlines()[1:]) <= 600
    for log in (kept / "logs").rglob("*.csv"):
        assert all(int(line.split(",")[0]) <= 600 for line in log.read_text().splitlines() if line[:1].isdigit())
    assert int(load_trajectories(kept / "dataset")["step"].max()) <= 600

    # kept while a checkpoint is being saved: the newest moved to checkpoint.prev.pt, the new one not written yet
    saving = tmp_path / "saving"
    shutil.copytree(killed, saving)
    os.replace(saving / "checkpoint.pt", saving / "checkpoint.prev.pt")
    assert main(["keep", str(saving), str(tmp_path / "saving-kept"), "--no-checkpoint"]) == 0
    assert "at its step 600" in capsys.readouterr().out
    assert not (tmp_path / "saving-kept" / "checkpoint.pt").exists()
    assert (tmp_path / "saving-kept" / "eval.csv").read_bytes() == (kept / "eval.csv").read_bytes()

    # --rows-only: the rows to the newest checkpoint's step beside the checkpoint of an earlier copy
    early = tmp_path / "early"  # the run as it was at its checkpoint at step 300
    shutil.copytree(killed, early)
    os.replace(early / "checkpoint.prev.pt", early / "checkpoint.pt")
    rows = tmp_path / "rows"
    assert main(["keep", str(early), str(rows)]) == 0
    assert "at its step 300" in capsys.readouterr().out
    assert main(["keep", str(killed), str(rows), "--rows-only"]) == 0
    assert (f"kept the rows of {killed} to its step 600 in {rows}, which resumes from its earlier checkpoint at "
            "step 300") in capsys.readouterr().out
    assert (rows / "checkpoint.pt").read_bytes() == (killed / "checkpoint.prev.pt").read_bytes()
    for name in ("eval.csv", "curriculum.csv"):
        assert (rows / name).read_bytes() == (kept / name).read_bytes()
    assert int(load_trajectories(rows / "dataset")["step"].max()) <= 600
    for args, message in [([str(early), str(kept), "--rows-only"], "after the newest of"),
                          ([str(killed), str(tmp_path / "fresh"), "--rows-only"], "holds no readable checkpoint"),
                          ([str(reference), str(whole := tmp_path / "whole"), "--rows-only"], "has finished"),
                          ([str(killed), str(rows), "--rows-only", "--checkpoint"], "not both")]:
        assert main(["keep", *args]) == 2
        assert message in capsys.readouterr().err
    assert (kept / "checkpoint.pt").read_bytes() == (killed / "checkpoint.pt").read_bytes()
    assert not (tmp_path / "fresh").exists() and not whole.exists()
    train(run_config(), rows, resume=True, progress=False)  # from 300, redoing the steps to 600
    assert curves(rows) == curves(reference)

    train(run_config(), kept, resume=True, progress=False)  # in its new place
    assert curves(kept) == curves(reference)

    assert main(["keep", str(reference), str(whole)]) == 0
    assert "as it finished" in capsys.readouterr().out
    assert not (whole / "checkpoint.pt").exists()  # not needed to read a finished run, and large
    assert snapshot(whole) == {k: v for k, v in snapshot(reference).items() if not k.startswith("checkpoint")}
    assert main(["keep", str(reference), str(whole), "--checkpoint"]) == 0  # an earlier copy is replaced
    assert (whole / "checkpoint.pt").is_file()

    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    another = tmp_path / "another"  # another run (another seed), before its first checkpoint
    another.mkdir()
    (another / "config.json").write_text(json.dumps({**json.loads((reference / "config.json").read_text()), "seed": 1}))
    shutil.copy(reference / "eval.csv", another / "eval.csv")
    for args, message in [([str(tmp_path / "other"), str(tmp_path / "x")], "needs config.json and eval.csv"),
                          ([str(reference), str(tmp_path / "other")], "holds something else than a copy of this run"),
                          ([str(reference), str(another)], "--overwrite to replace it"),
                          ([str(reference), str(reference / "copy")], "not in it or above it"),
                          ([str(killed), str(tmp_path)], "not in it or above it"),
                          ([str(another), str(tmp_path / "y")], "no checkpoint yet")]:
        assert main(["keep", *args]) == 2
        assert message in capsys.readouterr().err
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"
    assert json.loads((another / "config.json").read_text())["seed"] == 1
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    assert main(["keep", str(reference), str(another), "--overwrite"]) == 0
    assert json.loads((another / "config.json").read_text())["seed"] == 0 and (another / "summary.json").is_file()


def test_atomic_write_replaces_the_file_whole_and_keeps_its_permissions(tmp_path):
    from pidcrl.checkpoint import atomic_write_bytes

    path = tmp_path / "sub" / "eval.csv"
    atomic_write_bytes(path, b"step\r\n")
    assert path.read_bytes() == b"step\r\n" and path.stat().st_mode & 0o777 == 0o644  # readable by all, as a CSV is
    path.chmod(0o600)
    atomic_write_bytes(path, b"step\r\n100\r\n")
    assert path.read_bytes() == b"step\r\n100\r\n" and path.stat().st_mode & 0o777 == 0o600
    assert sorted(p.name for p in path.parent.iterdir()) == ["eval.csv"]  # no temporary file left
