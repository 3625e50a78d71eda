"""`rover calibrate` and the in-process closed loop it runs on.

- the closed loop gives the very same truth, commands and F/T messages as a lockstep trial
  through the real services over the bus;
- a tiny fit writes a calibration file that the plant loads, with its residuals;
- the calibrated default (configs/scenarios/paper.toml -> configs/calibration/paper.toml)
  reproduces the calibration row as far as the fit got, and the physics of the gap.
"""

from __future__ import annotations

import math
import subprocess
import sys

import msgspec
import pytest

from services.lab.analysis import load_run
from services.lab.campaign import run_campaign
from services.lab.closed_loop import TrialSpec, simulate, simulate_batch
from services.config import CONFIG_DIR, ConfigError
from services.plant.run import PlantRun, load_calibration, plant_inputs
from services.plant.scenario import load_scenario
from services.lab.calibration_file import write_calibration
from services.lab.objective import PARAMETERS
from services.lab.paper import CALIBRATION_ROW
from services.plant.params import load_vehicle
from services.plant.terramechanics import load_soil
from services.lab.tables import PAPER_STATISTIC, cell_rows
from services.rover import load_rover

SCENARIO = load_scenario()
CALIBRATION = load_calibration(SCENARIO.calibration)
ROVER = load_rover(SCENARIO.rover)


def by_stamp(truths):
    """One truth per stamp (the plant may send the first one twice to a slow subscriber)."""
    return sorted({t.stamp_ns: t for t in truths}.values(), key=lambda t: t.stamp_ns)


def test_closed_loop_equals_a_lockstep_trial_over_the_bus(tmp_path):
    run_campaign(tmp_path, speeds=(0.5,), modes=("decel",), n_trials=1, base_seed=1, jobs=1,
                 distance_m=3, progress=False)
    bus = load_run(tmp_path / "logs" / "decel-v050-t0.mcap")
    sim = simulate(SCENARIO, mode="decel", v_ref=0.5, seed=1, distance_m=3)
    assert len(sim.truths) > 1000 and sim.truths[-1].done
    assert by_stamp(bus.truths) == sim.truths  # bit for bit: same cores, same order
    assert [c.v for c in bus.commands] == [c.v for c in sim.commands]
    order = {name: k for k, name in enumerate(ROVER.names)}  # a stamp's wheels arrive in any order
    key = lambda m: (m.stamp_ns, order[m.wheel])  # noqa: E731
    assert sorted(bus.wrenches, key=key) == sim.wrenches  # the F/T the report pools, bit for bit
    assert cell_rows([bus], 0.5, "decel", ROVER) == cell_rows([sim], 0.5, "decel", ROVER)
    assert {len(c.v) for c in sim.commands} == {ROVER.count}
    assert any(min(c.v) < 0.5 for c in sim.commands)  # the controller did act


def test_batch_trials_equal_single_trials():
    trials = [TrialSpec("open", 0.5, 0), TrialSpec("decel", 0.7, 2)]
    batch = simulate_batch(SCENARIO, trials, distance_m=2)
    for trial, run in zip(trials, batch):
        one = simulate(SCENARIO, mode=trial.mode, v_ref=trial.v_ref, seed=trial.seed, distance_m=2)
        assert run.truths == one.truths and run.commands == one.commands


def test_tiny_fit_writes_a_file_the_plant_loads(tmp_path):
    out = tmp_path / "cal.toml"
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "calibrate", "--max-evals", "2", "--distance", "2",
         "--seeds", "0", "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    cal = load_calibration(str(out))
    assert cal.fit.evaluations == 2 and cal.fit.seeds == [0] and cal.fit.distance_m == 2
    assert {(c.mode, c.side) for c in cal.fit.cells} == set(CALIBRATION_ROW)
    for c in cal.fit.cells:
        assert c.residual == pytest.approx((c.sim_mean - c.paper_mean) / c.paper_std)
    spread = [math.log2(c.sim_std / c.paper_std) for c in cal.fit.cells if c.mode == "open"]
    assert cal.fit.objective == pytest.approx(sum(c.residual ** 2 for c in cal.fit.cells)
                                              + sum(s * s for s in spread))  # services.lab.objective
    scenario = msgspec.structs.replace(SCENARIO, calibration=str(out))
    run = PlantRun(scenario)
    assert run.soil == cal.soil
    assert run.params.grouser == cal.grouser
    assert "[grouser]" in out.read_text() and "[wheel]" not in out.read_text()


def test_the_committed_calibration_is_what_the_writer_writes(tmp_path):
    """configs/calibration/paper.toml is the TOML writer's output (tomli_w, with its comment
    block of bounds and base values) from the values it holds: nothing edited by hand."""
    base = (load_soil(CALIBRATION.fit.base_soil), load_vehicle(CALIBRATION.fit.rover))
    text = write_calibration(tmp_path / "paper.toml", CALIBRATION, PARAMETERS, base)
    assert text == (CONFIG_DIR / SCENARIO.calibration).read_text()
    assert "#   [grouser] ripple_x: fitted in [0, 2]; base 1.0" in text
    assert "#   [soil] friction_angle_deg: fitted in [30, 40] deg; base 35.0" in text


def test_bad_calibration_names_file_and_field(tmp_path):
    text = (CONFIG_DIR / SCENARIO.calibration).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("shear_modulus_lateral =", "shear_modulus_lateal =", 1))
    with pytest.raises(ConfigError, match=r"bad\.toml.*shear_modulus_lateal"):
        PlantRun(msgspec.structs.replace(SCENARIO, calibration=str(bad)))
    with pytest.raises(ConfigError, match=r"no such config file"):
        PlantRun(msgspec.structs.replace(SCENARIO, calibration="calibration/missing.toml"))
    with pytest.raises(ConfigError, match=r"calibration"):  # it supplies the soil: no silent swap
        plant_inputs(msgspec.structs.replace(SCENARIO, soil="soil/lll_dry_sand.toml"))


@pytest.fixture(scope="module")
def calibrated_rows():
    """The calibration trials on the default scenario (0.5 m/s, open and decel, the fit's
    seeds) pooled into the report's rows: {(mode, side): row}."""
    trials = [TrialSpec(m, 0.5, s) for m in ("open", "decel") for s in CALIBRATION.fit.seeds]
    runs = simulate_batch(SCENARIO, trials)
    return {(mode, row["side"]): row for mode in ("open", "decel")
            for row in cell_rows([r for r, t in zip(runs, trials) if t.mode == mode], 0.5, mode, ROVER)}


def paper_statistic(row: dict) -> tuple[float, float]:
    """(mean, std) of a row in the paper's statistic of its mode (tables.PAPER_STATISTIC)."""
    name = PAPER_STATISTIC[row["mode"]]
    return row[f"{name}_mean"], row[f"{name}_std"]


def test_the_campaign_default_is_the_committed_fit(calibrated_rows):
    assert SCENARIO.calibration == "calibration/paper.toml"
    assert CALIBRATION.fit.distance_m == SCENARIO.distance_m
    for cell in CALIBRATION.fit.cells:  # the file's cells are what the default runs give
        mean, std = paper_statistic(calibrated_rows[(cell.mode, cell.side)])
        assert (mean, std) == pytest.approx((cell.sim_mean, cell.sim_std), abs=1e-9)


@pytest.mark.parametrize("cell", list(CALIBRATION_ROW), ids=lambda c: "-".join(c))
def test_calibrated_default_matches_the_row_within_one_std(calibrated_rows, cell):
    """Issue 15's criterion: the OFF cells' mean and the ON cells' intervention-phase mean
    within one of the paper's std."""
    mean, std = CALIBRATION_ROW[cell]
    sim_mean, _ = paper_statistic(calibrated_rows[cell])
    assert abs(sim_mean - mean) <= std


@pytest.mark.parametrize("side", ["left", "right"])
def test_calibrated_off_spread_within_a_factor_of_two(calibrated_rows, side):
    """Issue 15's criterion: the OFF spread within a factor of two of the paper's. The right
    side's 0.501 x is at the edge (0.494 x through the Mini40 sensor shipped before issue 24's
    drive: the Mini45's coarser resolution adds its noise; docs/calibration.md)."""
    _, std = CALIBRATION_ROW[("open", side)]
    _, sim_std = paper_statistic(calibrated_rows[("open", side)])
    assert 0.5 <= sim_std / std <= 2.0


def test_calibrated_drawbar_pulls_balance_and_the_braked_side_drags(calibrated_rows):
    """Over the whole traversal the wheels' Fx sum to the rover's acceleration, about 0 N, in
    both modes (the momentum balance); while the controller intervenes the left (braked)
    wheels drag, the sign of the paper's ON-left cell, and open loop the left ones push."""
    whole = {k: row["fx_mean"] for k, row in calibrated_rows.items()}
    assert abs(whole[("open", "left")] + whole[("open", "right")]) < 0.5  # per side pair [N]
    assert abs(whole[("decel", "left")] + whole[("decel", "right")]) < 1.5
    assert calibrated_rows[("decel", "left")]["fx_int_mean"] < 0 < whole[("open", "left")]


def test_calibrated_default_at_held_out_speeds_drifts_open_and_holds_decel():
    trials = [TrialSpec(m, v, 0) for v in (0.3, 0.7) for m in ("open", "decel")]
    runs = simulate_batch(SCENARIO, trials)
    y = {(t.v_ref, t.mode): r.truths[-1].pose.y for t, r in zip(trials, runs)}
    for v in (0.3, 0.7):
        assert y[(v, "open")] < -0.5
        assert abs(y[(v, "decel")]) <= 0.5 * abs(y[(v, "open")])
        assert math.isfinite(y[(v, "decel")])
