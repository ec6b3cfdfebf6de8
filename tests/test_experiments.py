"""`sguide experiment` for the paper's figures: bad input, the curves, the drawn PNG, and
(slow) a real `--quick` run of fig3a that is killed in the middle and resumed."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import end_process
from PIL import Image, PngImagePlugin  # matplotlib's dependency (the test extra has both)

from sguide.common import tensorfile
from sguide.common.rundir import RunDir
from sguide.experiment import main as experiment_main
from sguide.figure_runs import FIGURES_EXPERIMENT, QUICK_SEEDS, QUICK_STEPS
from sguide.figures import (
    FIGURES,
    Curve,
    at_evaluations,
    binned,
    check_finished_run,
    eval_every_of,
    marked_for,
    over_seeds,
)
from sguide.plots import SERIES_KEY, check_png, draw_figure
from sguide.runner import BaselineJob, ExperimentError, claim_folder, lock_folder

# ------------------------------------------------------------------------- bad input


def test_an_unknown_figure_is_refused_by_name(capsys):
    with pytest.raises(SystemExit) as e:
        experiment_main(["fig9"])
    assert e.value.code == 2
    assert "invalid choice: 'fig9'" in capsys.readouterr().err


def test_zero_seeds_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "exp"
    assert experiment_main(["fig3a", "--seeds", "0", "--out", str(out)]) == 2
    assert "--seeds must be at least 1, not 0" in capsys.readouterr().err
    assert not out.exists()


def test_a_folder_of_another_experiment_is_refused(tmp_path, capsys):
    claim_folder(tmp_path, "compare", 100_000, ["sguidance", "ddpg"])
    assert experiment_main(["fig3a", "--out", str(tmp_path), "--summarise-only"]) == 2
    err = capsys.readouterr().err
    assert "holds the runs of experiment 'compare'" in err and str(tmp_path) in err


def test_a_folder_of_other_steps_is_refused(tmp_path, capsys):
    claim_folder(tmp_path, FIGURES_EXPERIMENT, 100_000, [])
    assert experiment_main(["fig4a", "--quick", "--out", str(tmp_path), "--summarise-only"]) == 2
    assert f"--steps {QUICK_STEPS}" in capsys.readouterr().err


def test_a_folder_with_foreign_runs_and_no_manifest_is_refused(tmp_path):
    (tmp_path / "to-go+td3" / "seed0").mkdir(parents=True)
    (tmp_path / "to-go+td3" / "seed0" / "train.log").write_text("")
    with pytest.raises(ExperimentError, match=r"variants \['to-go\+td3'\]"):
        claim_folder(tmp_path, FIGURES_EXPERIMENT, 2000, ["sguidance"])
    assert not (tmp_path / "manifest.json").exists()


def test_a_second_runner_on_one_folder_is_refused(tmp_path):
    fd = lock_folder(tmp_path)
    try:
        with pytest.raises(ExperimentError, match=f"pid {os.getpid()}"):
            lock_folder(tmp_path)
    finally:
        os.close(fd)
    os.close(lock_folder(tmp_path))  # released with its holder


# ---------------------------------------------------------------------------- curves


def test_episodes_are_binned_by_the_env_step_they_ended_at():
    rows = [{"env_step": 30.0, "r": 1.0}, {"env_step": 100.0, "r": 3.0}, {"env_step": 150, "r": 5}]
    assert binned(rows, lambda r: r["r"], 100) == {50.0: 2.0, 150.0: 5.0}


def test_mean_and_std_over_seeds_count_the_runs_at_each_point():
    c = over_seeds([{50.0: 2.0, 150.0: 5.0}, {50.0: 4.0}])
    assert c.env_step == [50.0, 150.0]
    assert c.mean == [3.0, 5.0] and c.std == [1.0, 0.0] and c.n == [2, 1]


def test_evaluations_land_on_their_period_though_they_wait_for_the_episode_end():
    rows = [
        {"env_step": 512.0, "success_rate": 0.1},
        {"env_step": 1043.0, "success_rate": 0.4},
        {"env_step": 1200.0, "success_rate": 0.5},  # the final one, at the run's end
    ]
    assert at_evaluations(rows, 500, 1200) == {500.0: 0.1, 1000.0: 0.4, 1200.0: 0.5}


def test_the_evaluation_period_is_the_last_one_the_runs_are_given():
    flags = [
        "--set",
        "train.eval_every=5000",
        "--set",
        "viz.sink=off",
        "--set",
        "train.eval_every=500",
    ]
    assert eval_every_of(flags, 10_000) == 500
    assert eval_every_of(["--world", "gazebo"], 10_000) == 10_000


# ------------------------------------------------------------------------ the PNG check


def _drawn(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    fig = FIGURES["fig5b"]
    x = [500.0, 1000.0, 1500.0]
    panels = {
        p: {s.label: Curve(x, [0.1 * i, 0.3 * i, 0.2 * i], [0.05] * 3, [2] * 3) for s in fig.series}
        for i, p in enumerate(("reward", "success", "usage"), start=1)
    }
    png = tmp_path / "fig5b.png"
    return png, draw_figure(png, fig, panels, "test curves")


def test_a_drawn_figure_passes_the_check_and_names_its_series(tmp_path):
    png, colours = _drawn(tmp_path)
    assert check_png(png) == []
    assert list(colours) == [s.label for s in FIGURES["fig5b"].series]
    assert json.loads(Image.open(png).text[SERIES_KEY]) == colours


def test_the_check_finds_a_series_that_is_not_drawn(tmp_path):
    png, colours = _drawn(tmp_path)
    label, colour = next(iter(colours.items()))
    image = np.asarray(Image.open(png).convert("RGB")).copy()
    rgb = np.array([int(colour[i : i + 2], 16) for i in (1, 3, 5)])
    image[np.all(np.abs(image.astype(int) - rgb) <= 40, axis=-1)] = 255
    info = PngImagePlugin.PngInfo()
    info.add_text(SERIES_KEY, json.dumps(colours))
    Image.fromarray(image).save(png, pnginfo=info)
    problems = check_png(png)
    assert len(problems) == 1 and repr(label) in problems[0]


def test_the_check_finds_a_blank_or_small_png(tmp_path):
    png, colours = _drawn(tmp_path)
    info = PngImagePlugin.PngInfo()
    info.add_text(SERIES_KEY, json.dumps(colours))
    Image.new("RGB", (200, 100), "white").save(png, pnginfo=info)
    problems = " ".join(check_png(png))
    assert "smaller than" in problems and "blank" in problems and "not drawn" in problems


def test_under_the_authors_preset_what_their_code_lacks_says_so(tmp_path):
    authors = marked_for(FIGURES["fig4b"], "authors")
    assert [s.label for s in authors.series] == [
        "StickBreaking1",
        "StickBreaking2 (beyond their code)",
        "Softmax (beyond their code)",
    ]
    fig3a = [s.label for s in marked_for(FIGURES["fig3a"], "authors").series]
    assert fig3a[:4] == ["SGuidance", "DDPG (vanilla)", "PID", "OA"]  # all in their code
    assert fig3a[4:] == ["MoveBase (beyond their code)", "Oracle (beyond their code)"]
    assert marked_for(FIGURES["fig4b"], "paper") == FIGURES["fig4b"]
    # Their code turns the heuristics off by a fixed ramp, not at 15 % usage.
    fig5b = [s.label for s in marked_for(FIGURES["fig5b"], "authors").series]
    assert fig5b == ["turned off by a ramp, 70k-80k steps", "never turned off"]
    assert FIGURES["fig5b"].series[0].label == "turn-off at 15 % usage"


def test_baselines_are_evaluated_under_the_runs_preset(tmp_path):
    """The flat lines follow the trained runs' crash rule, time-out and controller forms."""
    job = BaselineJob("oa", "oa", "stage", 100, tmp_path, preset="authors")
    cmd = job.next_command(None)
    assert (
        cmd[cmd.index("--preset") + 1] == "authors" and cmd[cmd.index("--controller") + 1] == "oa"
    )
    assert "--preset" not in BaselineJob("oa", "oa", "stage", 100, tmp_path).next_command(None)


# ------------------------------------------------------- a real quick run, killed and resumed


def _experiment(out: Path, *more: str) -> list[str]:
    return [sys.executable, "-m", "sguide.cli", "experiment", "fig3a", "--quick", "--jobs", "2",
            "--out", str(out), *more]  # fmt: skip


def _checkpoint_step(d: Path) -> int | None:
    try:
        return int(tensorfile.load_meta(RunDir(d).trainer_checkpoint, "trainer")["env_step"])
    except (OSError, KeyError, ValueError, tensorfile.TensorFileError):
        return None


def _env_steps(d: Path) -> list[int]:
    with (d / "metrics.csv").open() as f:
        return [int(r["env_step"]) for r in csv.DictReader(f)]


def _last_env_step(d: Path) -> int:
    try:  # a run still writes its file: the last line may be half written
        return _env_steps(d)[-1] if (d / "metrics.csv").exists() else 0
    except (ValueError, IndexError, TypeError):
        return 0


@pytest.fixture(scope="module")
def quick_fig3a(tmp_path_factory):
    """fig3a --quick, killed (the runner and its runs, SIGKILL) once a run has a checkpoint
    and episodes after it, then run again to the end."""
    out = tmp_path_factory.mktemp("fig3a") / "paper-quick"
    first = subprocess.Popen(
        _experiment(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    killed, deadline = None, time.monotonic() + 400
    try:
        while killed is None and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.5)
            for d in sorted(out.glob("*/seed*")):
                step = _checkpoint_step(d)
                if step and _last_env_step(d) > step:
                    killed = (d, step)
                    break
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    assert killed is not None, "no run reached a checkpoint before the deadline"
    d, step = killed
    assert not (d / "done.json").exists()
    second = subprocess.run(_experiment(out), capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr[-3000:]
    return out, d, step, second


@pytest.mark.slow
def test_a_killed_run_continues_from_its_checkpoint(quick_fig3a):
    out, d, step, _ = quick_fig3a
    log = (d / "train.log").read_text()
    assert f"resumed {d} at env step {step}" in log
    steps = _env_steps(d)
    assert steps == sorted(set(steps)), "episodes after the checkpoint were written twice"
    assert step < steps[-1] <= QUICK_STEPS  # the episode cut off at the end is not a row
    assert json.loads((d / "done.json").read_text())["env_steps"] == QUICK_STEPS
    assert check_finished_run(d, QUICK_STEPS) is None
    # Finished: its replay checkpoint (most of its disk) is gone, the learner's is kept.
    assert not RunDir(d).replay_checkpoint.exists() and RunDir(d).learner_checkpoint.is_file()


@pytest.mark.slow
def test_the_runner_reports_runs_done_running_and_an_eta(quick_fig3a):
    err = quick_fig3a[3].stderr
    lines = re.findall(r"(\d+)/(\d+) runs done, (\d+) running, (\d+) waiting; .*; ETA (.+)", err)
    assert lines, err[-2000:]
    done, total, running, waiting, _ = lines[0]
    assert int(total) == 8 and int(done) + int(running) + int(waiting) == 8  # 4 runs, 4 baselines


@pytest.mark.slow
def test_the_curves_csv_holds_every_series_over_both_seeds(quick_fig3a):
    out = quick_fig3a[0]
    with (out / "figures" / "fig3a.csv").open() as f:
        rows = list(csv.DictReader(f))
    labels = {s.label for s in FIGURES["fig3a"].series}
    assert {r["series"] for r in rows if r["panel"] == "reward"} == labels
    # DDPG-alone success at the end: the mean over the seeds' final evaluations.
    finals = [
        float(list(csv.DictReader((out / "sguidance" / f"seed{k}" / "eval.csv").open()))[-1][
            "success_rate"
        ])
        for k in range(QUICK_SEEDS)
    ]  # fmt: skip
    last = [r for r in rows if r["panel"] == "success" and r["series"] == "SGuidance"][-1]
    assert float(last["env_step"]) == QUICK_STEPS and int(last["n"]) == QUICK_SEEDS
    assert float(last["mean"]) == pytest.approx(np.mean(finals), abs=1e-5)
    # A baseline is one evaluation, drawn flat: its eval.json's mean return at both ends.
    oracle = json.loads((out / "baselines" / "stage" / "oracle" / "eval.json").read_text())
    flat = [r for r in rows if r["panel"] == "reward" and r["series"] == "Oracle"]
    assert [float(r["mean"]) for r in flat] == pytest.approx([oracle["mean_return"]] * 2, 1e-5)


@pytest.mark.slow
def test_the_png_is_drawn_with_every_series_of_the_legend(quick_fig3a):
    png = quick_fig3a[0] / "figures" / "fig3a.png"
    assert check_png(png) == []
    colours = json.loads(Image.open(png).text[SERIES_KEY])
    assert list(colours) == [s.label for s in FIGURES["fig3a"].series]


@pytest.mark.slow
def test_a_corrupt_run_is_set_aside_and_run_again(quick_fig3a):
    out = quick_fig3a[0]
    d = out / "ddpg" / "seed1"
    with (d / "metrics.csv").open("a") as f:
        f.write("not,a,row\n")
    assert "not a number" in check_finished_run(d, QUICK_STEPS)
    again = subprocess.run(_experiment(out), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"{d} is corrupt" in again.stderr
    assert (out / "ddpg" / "seed1.corrupt1" / "metrics.csv").exists()
    assert check_finished_run(d, QUICK_STEPS) is None  # trained again, whole
    with (out / "figures" / "fig3a.csv").open() as f:
        last = [r for r in csv.DictReader(f) if r["series"] == "DDPG (vanilla)"][-1]
    assert int(last["n"]) == QUICK_SEEDS


@pytest.mark.slow
def test_successive_goals_start_each_leg_where_the_last_ended(quick_fig3a, tmp_path):
    from sguide.successive_goals import draw_trajectory, drive_to_goals

    policy = RunDir(quick_fig3a[0] / "sguidance" / "seed0").policy
    drive = drive_to_goals(policy, 3)
    legs = drive["legs"]
    assert 1 <= len(legs) <= 3 and drive["world"] == "stage"
    assert drive["reached"] == sum(leg["event"] == "reach" for leg in legs)
    assert all(leg["event"] in ("reach", "crash", "timeout") for leg in legs)
    assert len(legs) == 3 or legs[-1]["event"] == "crash"  # only a crash ends the drive early
    for before, after in zip(legs, legs[1:], strict=False):
        assert after["poses"][0][:2] == pytest.approx(before["poses"][-1][:2], abs=1e-6)
    png = tmp_path / "goals.png"
    colours = draw_trajectory(png, drive, "test")
    assert len(colours) == len(legs) and check_png(png) == []


@pytest.mark.slow
def test_sigterm_stops_the_runner_and_its_runs(tmp_path):
    out = tmp_path / "paper-quick"
    runner = subprocess.Popen(
        _experiment(out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob("*/seed*/metrics.csv")) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert list(out.glob("*/seed*/metrics.csv")), "no run started"
        runner.send_signal(signal.SIGTERM)
        _, err = runner.communicate(timeout=30)
    finally:
        end_process(runner)
    assert runner.returncode == 130 and "the same command continues it" in err
    # The runs held the folder's lock too (inherited): it is free, so none of them lives.
    os.close(lock_folder(out))
