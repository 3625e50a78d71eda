"""A reduced campaign end to end: trials through the real services, the report from the logs."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.lab.analysis import active_truths, load_run, side_samples
from services.sensors.config import default_ft
from services.lab.report import TABLE_COLUMNS
from services.rover import load_rover
from services.sensors.models import wheel_force
from tests.conftest import terminal_sigint, wait_until

EX1 = load_rover("rovers/ex1.toml")  # the default scenario's rover


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "campaign", "paper", "--out", str(out), "--speeds", "0.5",
         "--trials", "1", "--modes", "open", "decel", "--distance", "4", "--report"],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_one_mcap_log_per_trial_and_a_manifest(campaign):
    manifest = json.loads((campaign / "campaign.json").read_text())
    assert [t["rover_id"] for t in manifest["trials"]] == ["open-v050-t0", "decel-v050-t0"]
    assert manifest["rover"] == "rovers/ex1.toml"  # the scenario's, where rover report finds it
    for trial in manifest["trials"]:
        assert trial["ok"] and (campaign / trial["log"]).stat().st_size > 0


def test_report_table_is_computed_from_the_logs(campaign):
    with (campaign / "report" / "table.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == TABLE_COLUMNS
    assert [(r["mode"], r["side"]) for r in rows] == [
        ("decel", "left"), ("decel", "right"), ("open", "left"), ("open", "right")]
    for row in rows:  # recompute every cell straight from the trial's MCAP log
        run = load_run(campaign / "logs" / f"{row['mode']}-v050-t0.mcap")
        assert {len(t.wheels) for t in run.truths} == {EX1.count}
        active = active_truths(run.truths)
        samples = side_samples(active, EX1, row["side"])  # the truth, beside the F/T
        assert float(row["fx_truth_mean"]) == pytest.approx(samples["fx"].mean(), rel=1e-9)
        assert float(row["fz_truth_std"]) == pytest.approx(samples["fz"].std(), rel=1e-9)
        wheels = {EX1.wheels[i].name: EX1.wheels[i] for i in EX1.indices(row["side"])}
        forces = np.array([wheel_force(w, default_ft(), wheels[w.wheel]) for w in run.wrenches
                           if w.wheel in wheels and active[0].stamp_ns <= w.stamp_ns <= active[-1].stamp_ns])
        assert int(row["n"]) == len(forces) == len(samples["fx"])  # an F/T sample per truth sample
        assert float(row["fx_mean"]) == pytest.approx(forces[:, 0].mean(), rel=1e-9)
        assert float(row["fz_std"]) == pytest.approx(forces[:, 2].std(), rel=1e-9)
        if row["mode"] == "open":
            assert int(row["n_int"]) == int(row["n"])
        else:
            assert 0 < int(row["n_int"]) < int(row["n"])
        assert float(row["y_final_mean"]) == pytest.approx(run.truths[-1].pose.y, rel=1e-9)
        assert float(row["cmd_max"]) == pytest.approx(max(max(c.v) for c in run.commands))
    open_left = next(r for r in rows if r["mode"] == "open" and r["side"] == "left")
    open_right = next(r for r in rows if r["mode"] == "open" and r["side"] == "right")
    assert float(open_left["fx_mean"]) > 0 > float(open_right["fx_mean"])  # the paper's OFF finding
    for figure in ("trajectories.png", "fx_bars.png", "commands_fx_05.png"):
        assert (campaign / "report" / figure).stat().st_size > 10_000
    report = (campaign / "report" / "report.md").read_text()
    assert "Calibration row" in report and "Net improvement of the right" in report


def test_ctrl_c_keeps_what_is_done_reportable_and_the_same_command_resumes(tmp_path):
    out = tmp_path / "cancelled"
    command = [sys.executable, "-m", "services.cli", "campaign", "paper", "--out", str(out),
               "--speeds", "0.5", "--trials", "3", "--modes", "open", "--jobs", "1", "--distance", "1.5"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=terminal_sigint)
    try:  # trial 1 started (its lane opened its log): trial 0 is done
        assert wait_until(lambda: (out / "logs" / "open-v050-t1.mcap").exists(), timeout=120)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "campaign: interrupted, 1 of 3 done" in err, err
    assert not (out / "logs" / "open-v050-t2.mcap").exists()  # the queued trial never started
    assert wait_until(lambda: not _processes_mentioning(str(out)), timeout=10)  # none left behind
    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["interrupted"] and manifest["planned"] == 3
    assert [(t["rover_id"], t["ok"]) for t in manifest["trials"]] == [("open-v050-t0", True)]
    report = subprocess.run([sys.executable, "-m", "services.cli", "report", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    assert "partial campaign (interrupted): 1 of 3 trials" in report.stderr
    first_log = (out / "logs" / "open-v050-t0.mcap").stat().st_mtime_ns
    again = subprocess.run(command, capture_output=True, text=True, timeout=300)  # no --force
    assert again.returncode == 0, again.stderr
    assert "resuming the interrupted campaign" in again.stderr and "1 of 3 trials done" in again.stderr
    manifest = json.loads((out / "campaign.json").read_text())
    assert "interrupted" not in manifest
    assert [(t["rover_id"], t["ok"]) for t in manifest["trials"]] == [
        ("open-v050-t0", True), ("open-v050-t1", True), ("open-v050-t2", True)]
    assert (out / "logs" / "open-v050-t0.mcap").stat().st_mtime_ns == first_log  # kept, not re-run
    other = _campaign("--out", str(out), *SHORT)  # a finished campaign is refused as before
    assert "holds a campaign already" in _one_line(other)


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                pids.append(int(entry.name))
        except OSError:
            pass
    return pids


# -- refused before anything runs: a directory holding a campaign, bad counts and speeds -----
def _campaign(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "campaign", "paper", *args],
                          capture_output=True, text=True, timeout=timeout)


def _one_line(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "unexpected error" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rover campaign: "), result.stderr
    return lines[0]


SHORT = ["--speeds", "0.5", "--trials", "1", "--modes", "open", "--distance", "1.5", "--jobs", "1"]


def test_an_out_directory_holding_a_campaign_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "old"
    (out / "logs").mkdir(parents=True)
    (out / "campaign.json").write_text('{"old": true}')
    (out / "logs" / "old.mcap").write_bytes(b"old")
    line = _one_line(_campaign("--out", str(out), *SHORT))
    assert f"--out {out} holds a campaign already (campaign.json, logs)" in line and "--force" in line
    assert sorted(p.name for p in out.rglob("*")) == ["campaign.json", "logs", "old.mcap"]
    assert (out / "campaign.json").read_text() == '{"old": true}'


def test_force_deletes_what_the_campaign_owns_says_so_and_keeps_the_rest(tmp_path):
    out = tmp_path / "old"
    for name in ("logs", "report", "services/open-v050-t0"):
        (out / name).mkdir(parents=True)
    (out / "campaign.json").write_text('{"old": true}')
    (out / "logs" / "decel-v070-t2.mcap").write_bytes(b"old")
    (out / "report" / "fx_bars.png").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    result = _campaign("--out", str(out), *SHORT, "--force", timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"deleted campaign.json, logs, services, report in {out}" in result.stderr
    assert [p.name for p in (out / "logs").iterdir()] == ["open-v050-t0.mcap"]  # no old log left
    assert not (out / "report").exists()  # no old figure left (no --report this time)
    assert (out / "notes.txt").read_text() == "mine"
    manifest = json.loads((out / "campaign.json").read_text())
    assert [t["rover_id"] for t in manifest["trials"]] == ["open-v050-t0"]


@pytest.mark.parametrize("args, wanted, unwanted", [
    (["--trials", "0"], ["--trials 0", "at least 1"], []),
    (["--jobs", "0"], ["--jobs 0"], []),
    (["--seed", "-1"], ["--seed -1"], []),
    (["--speeds", "0.1"], ["--speeds 0.1", "v_ref 0.1 below v_min 0.2", "controller.toml"],
     ["$.v_ref", "command line"]),
    (["--speeds", "0.5", "1.5"], ["--speeds 1.5", "top_speed", "ex1.toml"], ["$.v_ref", "command line"]),
    (["--speeds", "-0.5"], ["--speeds -0.5"], ["$.v_ref", "command line"]),
    (["--distance", "-1"], ["--distance"], ["command line"]),
], ids=["trials-0", "jobs-0", "seed", "speed-below-v_min", "speed-above-top", "negative-speed", "distance"])
def test_bad_counts_and_speeds_name_their_option_before_anything_runs(tmp_path, args, wanted, unwanted):
    out = tmp_path / "c"
    line = _one_line(_campaign("--out", str(out), "--modes", "open", *args))
    for text in wanted:
        assert text in line, line
    for text in unwanted:
        assert text not in line, line
    assert not out.exists()


@pytest.mark.parametrize("args, wanted, unwanted", [
    (["--trials", "0"], "--trials 0: at least 1", ["--jobs", "--seed"]),
    (["--jobs", "0"], "--jobs 0: at least 1", ["--trials", "--seed"]),
    (["--seed", "-1"], "--seed -1: seeds are >= 0", ["--trials", "--jobs"]),
], ids=["trials-0", "jobs-0", "seed"])
def test_the_entrapment_campaign_names_only_the_option_that_is_wrong(tmp_path, args, wanted, unwanted):
    out = tmp_path / "e"
    result = subprocess.run([sys.executable, "-m", "services.cli", "campaign", "entrapment",
                             "--out", str(out), *args], capture_output=True, text=True, timeout=60)
    line = _one_line(result)
    assert wanted in line and not any(flag in line for flag in unwanted), line
    assert not out.exists()


def test_a_v_ref_in_a_scenario_file_is_blamed_on_that_file(tmp_path):
    """v_ref is configs/controller.toml's (a campaign's speeds are --speeds): a scenario that
    still sets it is refused naming the scenario file and the field, not the command line."""
    from services.config import CONFIG_DIR

    scenario = tmp_path / "old-scenario.toml"
    scenario.write_text((CONFIG_DIR / "scenarios" / "paper.toml").read_text()
                        .replace("[scenario]\n", "[scenario]\nv_ref = 0.5\n", 1))
    line = _one_line(_campaign("--out", str(tmp_path / "c"), "--scenario", str(scenario), *SHORT))
    assert f"{scenario} [scenario]" in line and "v_ref" in line and "controller.toml" in line
    assert "command line" not in line
