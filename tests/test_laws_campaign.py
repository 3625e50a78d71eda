"""`rover campaign laws` (services/lab/laws_campaign.py) and the laws that measure in the
closed loop: the EKF's slip against the plant's own, the measuring laws through the real
services in lockstep (the sweep's cross-check: plant, sensors, controller and logger as
processes on a router, the controller reading the plant's wheel state over Zenoh) equal to
the in-process run figure for figure, and the campaign's table, figures and specs.

One LocalCluster of one worker for the module (closed at the end)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from services.config import CONFIG_DIR, ConfigError
from services.controller import measured_laws
from services.lab.closed_loop import simulate
from services.lab.laws_campaign import (COLUMNS, SCENARIOS, LawsScenario, entrapped, run_laws,
                                        soil_set, specs, write_report)
from services.lab.sweep import Engine, run_sweep
from services.lab.sweep_spec import load_spec, spec_from_dict
from services.plant.scenario import load_scenario
from services.rover import load_rover

OUTER_PATCH = "scenarios/soft-patch-outer.toml"


@pytest.fixture(scope="module")
def engine():
    with Engine(workers=1) as eng:
        eng.wait_for_workers(1)
        yield eng


def test_the_ekf_estimates_the_plants_side_slip_climbing_a_slope(monkeypatch):
    """The estimate against what we did not write: the plant's own slip of each wheel
    (the truth), on the uphill scenario where every wheel slips."""
    log = []
    original = measured_laws.SlipEkf.sides

    def sides(self, u, m):
        out = original(self, u, m)
        log.append((m, self.slip))
        return out

    monkeypatch.setattr(measured_laws.SlipEkf, "sides", sides)
    rec = simulate(load_scenario("scenarios/uphill.toml"), mode="slip-ekf", seed=0, distance_m=2.5)
    rover = load_rover("rovers/ex1.toml")
    truth = {t.stamp_ns: t for t in rec.truths}
    errors = []
    for status, (_, (s_left, s_right)) in zip(rec.statuses, log):
        t = truth[status.stamp_ns]
        if t.stamp_ns < 2_000_000_000:  # after the spin-up and the filter's first seconds
            continue
        for side, estimate in (("left", s_left), ("right", s_right)):
            errors.append(estimate - np.mean([t.wheels[i].slip for i in rover.indices(side)]))
    assert len(errors) > 50
    assert abs(np.mean(errors)) < 0.05 and np.sqrt(np.mean(np.square(errors))) < 0.08, (
        np.mean(errors), np.sqrt(np.mean(np.square(errors))))


def test_the_measuring_laws_through_the_services_equal_the_in_process_runs(engine, tmp_path):
    """Each law that measures, run again through `rover plant/sensors/controller/logger` in
    lockstep (its controller subscribed to the plant's wheel state and truth), gives the
    sweep row's figures exactly: the laws use only what the bus carries, and a tick's wheel
    state does not depend on message timing."""
    base = load_spec("sweeps/laws.toml").to_dict()
    base["sweep"] |= {"name": "laws-check", "scenario": OUTER_PATCH, "seeds": [1],
                      "replicates": None}
    for p in base["param"]:
        if p["name"] == "scenario.soil":
            p["values"] = p["values"][1:]  # the high set
        elif p["name"] == "scenario.distance_m":
            p["values"] = [1.5]
        elif p["name"] == "controller.mode":
            p["values"] = ["hybrid", "dynamic-vref", "slip-ekf"]
    spec = spec_from_dict(base, "laws check spec")
    result = run_sweep(spec, tmp_path, engine=engine, quiet=True, check=3)
    assert result.ok == 3 and result.check["checked"] == 3
    assert result.check["equal"] == 3, result.check


def test_the_campaign_writes_the_table_with_its_columns_a_figure_and_rerunnable_specs(
        engine, tmp_path):
    scenario = LawsScenario(OUTER_PATCH, 1.5)
    manifest = run_laws(tmp_path, (scenario,), ["decel", "kinematic", "slip-ekf"], trials=1,
                        quiet=True, engine=engine)
    assert manifest["sweeps"]["soft-patch-outer"]["ok"] == 6  # 3 laws x 2 soil sets x 1 seed
    write_report(tmp_path)
    with (tmp_path / "report" / "laws.csv").open() as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == COLUMNS
        table = list(reader)
    assert {(r["law"], r["soil_set"]) for r in table} == {
        (law, s) for law in ("decel", "kinematic", "slip-ekf") for s in ("low", "high")}
    by = {(r["law"], r["soil_set"]): r for r in table}
    assert all(r["scenario"] == "soft-patch-outer" and r["trials"] == "1" for r in table)
    assert float(by["decel", "low"]["cmd_max"]) <= 0.5  # deceleration-only: never above v_ref
    assert float(by["kinematic", "low"]["cmd_max"]) > 0.5
    assert all(float(r["progress_m"]) > 1.0 and float(r["energy_j"]) > 0 for r in table)
    assert (tmp_path / "report" / "laws_soft-patch-outer.png").stat().st_size > 10_000
    assert "| decel | soft-patch-outer (right) | high |" in (tmp_path / "report" / "laws.md").read_text()
    # each scenario's spec is a `rover sweep` spec: re-running it resumes, nothing to run
    spec_file = tmp_path / "sweeps" / "soft-patch-outer" / "spec.toml"
    again = run_sweep(load_spec(spec_file), spec_file.parent, engine=engine, quiet=True)
    assert again.ran == 0 and again.ok == 6
    assert json.loads((tmp_path / "campaign.json").read_text())["campaign"] == "laws"


def test_every_scenario_makes_a_valid_spec_and_the_soil_sets_are_low_and_high():
    made = specs()
    assert len(made) == len(SCENARIOS) >= 8
    for spec, item in zip(made, SCENARIOS):
        assert spec.sweep.scenario == item.file
        values = {p.name: p.values for p in spec.param}
        assert values["scenario.distance_m"] == [item.distance_m]
        assert sorted(soil_set(v) for v in values["scenario.soil"]) == ["high", "low"]
        assert len(values["controller.mode"]) >= 5


def test_a_soil_set_is_one_slip_sinkage_law_on_the_patches_too():
    for spec, item in zip(specs(), SCENARIOS):
        soil = next(p for p in spec.param if p.name == "scenario.soil")
        patches = load_scenario(item.file).terrain.patch
        assert len(soil.together or {}) == len(patches)
        for i, patch in enumerate(patches):
            paired = soil.together[f"scenario.terrain.patch.{i}.soil"]
            assert [soil_set(f) for f in paired] == [soil_set(f) for f in soil.values]
            assert all(Path(f).stem.startswith(Path(patch.soil).stem) for f in paired)
    assert any(p.terrain.patch for p in (load_scenario(i.file) for i in SCENARIOS))


def test_a_patch_soil_without_its_set_files_is_refused_naming_it(tmp_path):
    scenario = tmp_path / "patchy.toml"
    text = (CONFIG_DIR / "scenarios" / "soft-patch.toml").read_text()
    scenario.write_text(text.replace('soil = "soil/loose_sand_robomech2020.toml"',
                                     'soil = "soil/lll_dry_sand.toml"'))
    with pytest.raises(ConfigError, match=r"patch 0's soil soil/lll_dry_sand\.toml has no "
                                          r"slip-sinkage set file soil/lll_dry_sand_low\.toml"):
        specs([LawsScenario(str(scenario), 6.0)])


def test_entrapment_is_one_definition_stuck_or_a_wheel_entrapped():
    row = {"stuck": False, "left_entrapped": False, "right_entrapped": False}
    assert not entrapped(row)
    for key in row:
        assert entrapped(row | {key: True})
