"""The entrapment campaign: its scenarios, its trials through the services, its report.

- the shipped scenarios load, follow a path and say why they stress the controllers;
- a small campaign through the real services (a terrain scenario: cross slope, a soft patch,
  a path) gives, bit for bit, the truths and commands of the in-process closed loop, on one
  lane of services per job (services.lab.trials.run_lanes);
- a lane's trial after a trial of another scenario equals a trial of fresh processes, every
  message of its log field by field;
- `rover report DIR` writes entrapment.csv with exactly its columns, one row per scenario and
  controller, the Markdown and the figures;
- the figures of a trial: entrapped when stuck or embedded, the outer side from the
  commands, the energy from the motors' positive work, peaks after the spin-up.
"""

from __future__ import annotations

import csv
import json

import pytest

from schemas.messages import ControllerStatus, Pose, Truth, Twist, WheelState, WheelTruth
from services.config import CONFIG_DIR
from services.lab.closed_loop import simulate
from services.lab.entrapment import (COLUMNS, SCENARIOS, STARTUP_S, TrialRun, energy,
                                     load_trial, outer_side, rows, run_entrapment,
                                     trial_metrics)
from services.lab.analysis import read_messages
from services.lab.report import write_report
from services.lab.trials import Lane, Trial, run_trial
from services.plant.params import load_vehicle
from services.plant.scenario import load_scenario
from services.rover import load_rover

EX1 = load_rover()
LIMIT = load_vehicle().entrapment.sinkage_max


@pytest.mark.parametrize("file", SCENARIOS)
def test_the_shipped_scenarios_follow_a_path_and_say_why(file):
    scenario = load_scenario(file)
    assert scenario.path.given and scenario.calibration == "calibration/paper.toml"
    text = (CONFIG_DIR / file).read_text()
    assert "Why it stresses the controllers" in text and "chosen" in text


def _terrain_scenario(tmp_path) -> str:
    """A short scenario with everything at once: a 10 deg cross slope, a soft patch under the
    left wheels from 0.5 m on, a straight path."""
    text = (CONFIG_DIR / "scenarios/soft-patch.toml").read_text()
    text = (text.replace('name = "soft-patch"', 'name = "terrain-check"')
            .replace("slope_across_deg = 0.0", "slope_across_deg = 10.0")
            .replace("x_min = 2.0", "x_min = 0.5"))
    (tmp_path / "terrain-check.toml").write_text(text)
    return str(tmp_path / "terrain-check.toml")


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("entrapment")
    scenario = _terrain_scenario(tmp)
    done = run_entrapment(tmp / "out", scenarios=(scenario,), modes=("decel", "kinematic"),
                          n_trials=1, jobs=2, base_seed=1, distance_m=3.0, progress=False)
    assert all(t.ok for t in done), [t.error for t in done]
    return tmp / "out", scenario


def test_the_closed_loop_is_bit_identical_to_the_services_on_a_terrain_scenario(campaign):
    out, scenario = campaign
    for mode in ("decel", "kinematic"):
        bus = load_trial(out / "logs" / f"terrain-check-{mode}-t0.mcap")
        sim = simulate(load_scenario(scenario), mode=mode, v_ref=0.5, seed=1, distance_m=3.0)
        assert len(sim.truths) > 1000 and sim.truths[-1].done
        assert bus.truths == sim.truths  # bit for bit: same cores, same order
        assert [c.v for c in bus.commands] == [c.v for c in sim.commands]
        assert [s.psi_ref for s in bus.statuses] == [s.psi_ref for s in sim.statuses]
        assert len({s.psi_ref for s in sim.statuses}) > 10  # the guidance did steer
        # one wheel state per tick stepped: a command answering the last truth (the run
        # ended on a tick's boundary) steps nothing
        stepped = [c for c in sim.commands if c.imu_stamp_ns < sim.truths[-1].stamp_ns]
        assert len(bus.states) == len(stepped)


def test_the_campaign_runs_its_trials_on_lanes_of_services(campaign):
    out, _ = campaign
    # one set of service logs per lane (jobs=2), not one per trial of fresh processes
    assert sorted(p.name for p in (out / "services").iterdir()) == ["lane0", "lane1"]


COMPARED = ("Truth", "Imu", "Wrench", "PrismPosition", "WheelCommand", "ControllerStatus", "WheelState")


def test_a_lanes_terrain_trial_equals_a_fresh_processes_trial(router, tmp_path):
    scenario = _terrain_scenario(tmp_path)
    decel = lambda name: Trial(rover_id=name, mode="decel", v_ref=0.5, trial=0, seed=1,  # noqa: E731
                               log=f"logs/{name}.mcap")
    lane = Lane("lane0", router, "scenarios/paper.toml", tmp_path).start()  # no path, flat
    try:  # first another scenario (another start heading, another law and seed), then ours
        first = lane.run(Trial(rover_id="heading-kinematic", mode="kinematic", v_ref=0.5, trial=0,
                               seed=4, log="logs/heading.mcap"),
                         "scenarios/heading-error.toml", tmp_path, distance_m=0.6)
        again = lane.run(decel("lane-decel"), scenario, tmp_path, distance_m=1.0)
    finally:
        assert lane.close() == []  # every service stopped cleanly
    assert first.ok and again.ok, (first.error, again.error)
    fresh = run_trial(decel("fresh-decel"), router, scenario, tmp_path, [], distance_m=1.0)
    assert fresh.ok, fresh.error
    ours = read_messages(tmp_path / again.log, COMPARED)
    theirs = read_messages(tmp_path / fresh.log, COMPARED)
    for name in COMPARED:
        assert ours[name] and len(ours[name]) == len(theirs[name]), name
        assert ours[name] == theirs[name], name  # bit for bit: msgspec compares every field
    assert ours["Truth"][-1].done
    assert len({s.psi_ref for s in ours["ControllerStatus"]}) > 10  # the guidance steered


def test_rover_report_writes_the_entrapment_table_and_figures(campaign):
    out, _ = campaign
    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["campaign"] == "entrapment" and manifest["trials_per_cell"] == 1
    text = write_report(out)  # `rover report DIR` dispatches an entrapment campaign
    with (out / "report" / "entrapment.csv").open() as f:
        reader = csv.DictReader(f)
        table = list(reader)
    assert tuple(reader.fieldnames) == COLUMNS
    assert [(r["scenario"], r["mode"]) for r in table] == [("terrain-check", "decel"),
                                                           ("terrain-check", "kinematic")]
    for r in table:
        assert int(r["trials"]) == 1 and int(r["entrapped"]) == 0
        assert float(r["progress_m"]) == pytest.approx(3.0, abs=0.1)
        assert 10.0 < float(r["sinkage_outer_peak_mm"]) < 50.0
        assert float(r["energy_j"]) > 0
    assert "## terrain-check" in text and "Per seed" in text
    for name in ("entrapment.md", "entrapment_sinkage.png", "entrapment_trajectories.png"):
        assert (out / "report" / name).stat().st_size > 0


# ------------------------------------------------------------------------------ pure figures

def _truth(k: int, x: float, sinkage: float = 0.02, slip: float = 0.1, stuck: bool = False):
    wheel = WheelTruth(slip=slip, slip_angle=0.0, sinkage=sinkage, fx=0.0, fy=0.0, fz=59.0,
                       torque=0.0, omega=5.0, entrapped=False)
    return Truth(stamp_ns=k * 5_000_000, seq=k, pose=Pose(x=x, y=0.01 * x, yaw=0.0),
                 twist=Twist(vx=0.5, vy=0.0, yaw_rate=0.0, ax=0.0, ay=0.0),
                 wheels=[wheel] * 4, stuck=stuck, done=False)


def _status(v_left: float, v_right: float) -> ControllerStatus:
    return ControllerStatus(stamp_ns=0, seq=0, mode="kinematic", imu_stamp_ns=0, psi=0.0,
                            psi_ref=0.0, theta=0.0, theta_prime=0.0, u=0.0, v_left=v_left,
                            v_right=v_right, at_floor_left=False, at_floor_right=False,
                            at_ceiling=False, fault="", samples=0, rejected=0)


def test_a_trial_is_entrapped_when_stuck_or_embedded_and_peaks_skip_the_spin_up():
    scenario = load_scenario("scenarios/cross-slope.toml")
    spin_up = [_truth(k, 0.0, slip=1.0) for k in range(round(STARTUP_S / 0.005))]
    calm = [_truth(k + len(spin_up), 0.0025 * k) for k in range(400)]
    m = trial_metrics(TrialRun(spin_up + calm, [], [], []), scenario, "decel", 0, EX1, "right",
                      LIMIT, 0.99)
    assert not (m.stuck or m.embedded or m.entrapped) and m.completed
    assert m.slip_outer_peak == pytest.approx(0.1)  # the spin-up's slip 1.0 left out
    assert m.sinkage_outer_peak_mm == pytest.approx(20.0)
    assert m.progress_m == pytest.approx(1.0 - 0.0025) and m.y_final_m == pytest.approx(0.01 - 2.5e-5)
    deep = calm[:-1] + [_truth(999, 1.0, sinkage=LIMIT + 1e-3)]
    assert trial_metrics(TrialRun(deep, [], [], []), scenario, "kinematic", 0, EX1, "right",
                         LIMIT, 1.0).entrapped
    stuck = calm[:-1] + [_truth(999, 0.5, stuck=True)]
    m = trial_metrics(TrialRun(stuck, [], [], []), scenario, "kinematic", 0, EX1, "right", LIMIT,
                      5.0)
    assert m.entrapped and m.stuck and not m.embedded and not m.completed
    (row,) = rows([m])
    assert tuple(row) == COLUMNS and row["entrapped"] == 1 and row["trials"] == 1


def test_the_outer_side_is_the_one_commanded_faster_and_energy_the_motors_positive_work():
    faster_right = TrialRun([_truth(0, 0.0)], [], [_status(0.45, 0.5), _status(0.5, 0.5)], [])
    assert outer_side([("kinematic", faster_right), ("open", faster_right)]) == "right"
    faster_left = TrialRun([_truth(0, 0.0)], [], [_status(0.6, 0.4)], [])
    assert outer_side([("decel", faster_left)]) == "left"
    drifted_right = TrialRun([_truth(0, -100.0)], [], [], [])  # y = -1 m: open loop only
    assert outer_side([("open", drifted_right)]) == "right"
    states = [WheelState(stamp_ns=k * 20_000_000, seq=k, omega=[5.0, 5.0, -1.0, 5.0],
                         v_rim=[0.5] * 4, torque=[2.0, 2.0, 3.0, -1.0],
                         at_torque_limit=[False] * 4) for k in range(51)]
    assert energy(states) == pytest.approx(2 * 10.0 * 1.0)  # two wheels at 10 W for 1 s
