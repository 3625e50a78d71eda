"""Terrain in the plant: slopes, a height grid, soil patches (services.plant.terrain, kernel).

The physics' signs and trends: a cross slope pulls the rover downhill, and more the steeper
it is; the normal loads shift downhill and carry W cos(slope); uphill the wheels slip more;
a softer patch sinks the wheels over it more; flat terrain, given any way, reproduces the
flat plant bit for bit.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from services.config import CONFIG_DIR, ConfigError
from services.plant import kernel
from services.plant.params import load_vehicle
from services.plant.run import PlantRun
from services.plant.scenario import load_scenario
from services.plant.terrain import FLAT, Patch, Terrain, TerrainMap, _patch_weight
from services.plant.terramechanics import WheelTable, load_soil
from services.plant.vehicle import Vehicle

SOIL = load_soil()
EX1 = load_vehicle()
LEFT, RIGHT = list(EX1.indices("left")), list(EX1.indices("right"))
SOFT = "soil/loose_sand_robomech2020.toml"
DT = 0.02
# EX1 with the long grousers on every wheel: left-right symmetric, so any drift is the slope's
# a symmetric EX1: equal grousers and no grouser-passage ripple (whose phases, drawn per
# wheel, differ left and right)
EQUAL = msgspec.structs.replace(
    EX1, wheel=[msgspec.structs.replace(w, grouser_height=0.015) for w in EX1.wheel],
    grouser=msgspec.structs.replace(EX1.grouser, ripple_x=0.0, ripple_z=0.0))
_TABLES: dict = {}


def table(soil=SOIL, params=EQUAL) -> WheelTable:
    key = (soil.name, tuple(params.wheel_geometries()[0]))
    if key not in _TABLES:
        _TABLES[key] = WheelTable.build(soil, params.wheel_geometries()[0], params.table)
    return _TABLES[key]


def terrain(along=0.0, across=0.0, patches=(), grid="") -> TerrainMap:
    return TerrainMap.build(Terrain(slope_along_deg=along, slope_across_deg=across, grid=grid,
                                    patch=list(patches)), SOIL)


def vehicle(params=EQUAL, ground: TerrainMap | None = None, **kw) -> Vehicle:
    ground = ground or TerrainMap.flat_ground(SOIL.gravity)
    return Vehicle(params, SOIL, table=table(SOIL, params), terrain=ground,
                   patch_tables=[table(s, params) for s in ground.soils], **kw)


def drive(veh: Vehicle, seconds: float, cmd=(0.5,) * 4, after: float = 2.0) -> dict:
    """Hold ``cmd`` for ``seconds``; means after ``after`` of fz, slip, sinkage per wheel."""
    acc = {k: np.zeros(veh.n) for k in ("fz", "slip", "sinkage")}
    n = 0
    for _ in range(round(seconds / DT)):
        veh.step(list(cmd), DT)
        if veh.t > after:
            for k in acc:
                acc[k] += getattr(veh, k)[0]
            n += 1
    return {k: v / max(n, 1) for k, v in acc.items()}


def test_flat_terrain_given_as_a_zero_grid_or_with_a_far_patch_is_the_flat_plant_bit_for_bit(tmp_path):
    grid = tmp_path / "zeros.toml"
    grid.write_text('name = "zeros"\nx0 = -50.0\ny0 = -50.0\nspacing = 5.0\n'
                    f"heights = {[[0.0] * 21] * 21}\n")
    zero = terrain(grid=str(grid))
    assert zero.sloped  # the slope code runs, with a zero gradient
    far = terrain(patches=[Patch(soil=SOFT, x_min=100.0, x_max=101.0, y_min=0.0, y_max=1.0,
                                 edge=0.1)])
    cmd = (0.6, 0.45, 0.6, 0.45)  # a turn: every term of the pose update and the transfer acts
    runs = []
    for ground in (None, zero, far):
        veh = vehicle(EX1, ground, soil_variation=0.05, seed=3)
        drive(veh, 3.0, cmd)
        runs.append(veh)
    for other in runs[1:]:
        for name in ("pose", "q", "acc", "_out"):
            np.testing.assert_array_equal(getattr(other, name), getattr(runs[0], name), name)


def test_the_kernels_gradient_and_patch_weight_are_their_numpy_twins_and_a_plane_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    grid = tmp_path / "bumps.toml"
    heights = (0.05 * rng.standard_normal((6, 5))).round(4).tolist()
    grid.write_text(f'name = "bumps"\nx0 = -1.0\ny0 = -2.0\nspacing = 0.5\nheights = {heights}\n')
    for ground in (terrain(10.0, -5.0), terrain(3.0, 4.0, grid=str(grid))):
        for x, y in rng.uniform(-6, 6, (200, 2)):
            got = kernel.terrain_gradient(ground.hgrid, ground.hmeta, x, y)
            assert got == pytest.approx(tuple(map(float, ground.gradient(x, y))), abs=1e-12)
    plane = terrain(10.0, -5.0)
    for x, y in rng.uniform(-1e3, 1e3, (50, 2)):  # far beyond the 2 x 2 grid as well
        assert plane.gradient(x, y) == pytest.approx(
            (math.tan(math.radians(10.0)), math.tan(math.radians(-5.0))), abs=1e-12)
        assert float(plane.height(x, y)) == pytest.approx(
            x * math.tan(math.radians(10.0)) + y * math.tan(math.radians(-5.0)), abs=1e-9)
    patches = terrain(patches=[Patch(soil=SOFT, x_min=0.0, x_max=2.0, y_min=0.0, y_max=1.0,
                                     edge=0.2)]).patches
    for x, y in rng.uniform(-0.5, 2.5, (200, 2)):
        assert kernel.patch_weight(patches, 0, x, y) == pytest.approx(
            float(_patch_weight(patches[0], x, y)), abs=1e-15)
    assert kernel.patch_weight(patches, 0, 1.0, 0.5) == 1.0      # inside
    assert kernel.patch_weight(patches, 0, 0.0, 0.5) == 0.5      # on the edge: half and half
    assert kernel.patch_weight(patches, 0, -0.2, 0.5) == 0.0     # beyond the blend


def test_a_cross_slope_pulls_the_rover_downhill_and_more_so_when_steeper():
    final_y = {}
    for across in (-15.0, 0.0, 8.0, 15.0):
        veh = vehicle(ground=terrain(across=across))
        drive(veh, 8.0)
        final_y[across] = float(veh.y[0])
        if across:
            assert np.sign(veh.vy[0]) == -np.sign(across)  # sliding sideways, downhill
    assert abs(final_y[0.0]) < 1e-6  # symmetric rover on flat ground: straight
    assert final_y[15.0] < final_y[8.0] < -0.05  # rising to the left (+Y): pulled to -Y
    assert final_y[-15.0] == pytest.approx(-final_y[15.0], rel=1e-6)  # the mirror image


def test_normal_loads_shift_downhill_and_carry_w_cos_slope():
    across = 15.0
    veh = vehicle(ground=terrain(across=across))
    loads = drive(veh, 6.0)["fz"]
    weight = EQUAL.body.mass * SOIL.gravity
    assert loads.sum() == pytest.approx(weight * math.cos(math.radians(across)), rel=1e-3)
    assert min(loads[RIGHT]) > max(loads[LEFT])  # the downhill (right) wheels carry more
    # the roll moment of the ground's side force m g sin(slope), h below the centre of mass:
    # per wheel m h g sin / (4 b) on the track 2b (the axle formula of docs/plant.md)
    b = EQUAL.wheel[0].y
    shift = EQUAL.body.mass * EQUAL.body.cg_height * SOIL.gravity * math.sin(math.radians(across))
    assert (loads[RIGHT].mean() - loads[LEFT].mean()) / 2 == pytest.approx(shift / (4 * b), rel=0.1)
    flat = drive(vehicle(), 6.0)["fz"]
    assert flat.sum() == pytest.approx(weight, rel=1e-9)


def test_uphill_the_wheels_slip_more_the_rover_is_slower_and_travels_the_projection():
    slip, speed = {}, {}
    for along in (-10.0, 0.0, 10.0):
        veh = vehicle(ground=terrain(along=along))
        x0 = None
        for _ in range(round(6.0 / DT)):
            veh.step([0.5] * 4, DT)
            if veh.t > 3.0 and x0 is None:
                x0, t0, u = float(veh.x[0]), veh.t, []
            if x0 is not None:
                u.append(float(veh.vx[0]))
        slip[along] = float(veh.slip[0].mean())
        speed[along] = float(np.mean(u))
        # the pose moves by the horizontal projection of the speed along the slope
        assert (veh.x[0] - x0) / (veh.t - t0) == pytest.approx(
            speed[along] * math.cos(math.radians(along)), rel=2e-3)
    assert slip[10.0] > slip[0.0] + 0.02 > slip[-10.0] + 0.04
    assert speed[10.0] < speed[0.0] < speed[-10.0]


def test_a_softer_patch_sinks_the_wheels_over_it_more():
    firm = drive(vehicle(), 5.0)["sinkage"]
    left = Patch(soil=SOFT, x_min=-100.0, x_max=100.0, y_min=0.0, y_max=5.0, edge=0.1)
    half = drive(vehicle(ground=terrain(patches=[left])), 5.0)["sinkage"]
    assert min(half[LEFT]) > max(firm) + 0.008  # the left wheels over the soft sand
    assert half[RIGHT] == pytest.approx(firm[RIGHT], abs=1e-3)  # the right ones are not
    everywhere = Patch(soil=SOFT, x_min=-100.0, x_max=100.0, y_min=-5.0, y_max=5.0, edge=0.0)
    soft = drive(vehicle(ground=terrain(patches=[everywhere])), 5.0)["sinkage"]
    assert min(soft) > max(firm) + 0.008


def test_the_scenario_terrain_reaches_the_plant_where_the_patch_is():
    """soft-patch.toml through the plant: a wheel whose centre is on the patch (its soil weight
    >= 0.9) sinks deeper than any wheel on the field sand (weight 0). The wheel's own position
    decides, not the rover's: the open loop turns right (about 0.15 rad by X = 2 m), so its
    left wheels only cross the corner of the patch (weight at most 0.97), whose edge y = 0 is
    the path, and leave it within 0.6 m."""
    run = PlantRun(load_scenario("scenarios/soft-patch.toml"))
    patch = run.scenario.terrain.patch[0]
    row = [patch.x_min, patch.x_max, patch.y_min, patch.y_max, patch.edge]
    wheels = [(w.x, w.y) for w in run.rover.wheels]
    field, soft = [], []
    from schemas.messages import WheelCommand
    cmd = WheelCommand(stamp_ns=0, seq=0, mode="open", imu_stamp_ns=0, tick=0, v=[0.5] * 4)
    while run.truth().pose.x < patch.x_min + 1.0:
        run.apply(0, cmd)
        run.step()
        truth = run.truth()
        if truth.pose.x < 0.5:  # after the spin-up
            continue
        c, s = math.cos(truth.pose.yaw), math.sin(truth.pose.yaw)
        for (x, y), wheel in zip(wheels, truth.wheels):
            weight = _patch_weight(row, truth.pose.x + c * x - s * y, truth.pose.y + s * x + c * y)
            if weight >= 0.9:
                soft.append(wheel.sinkage)
            elif weight == 0.0:
                field.append(wheel.sinkage)
    assert soft and field
    assert min(soft) > max(field) + 0.005  # soft sand: a third deeper at least


@pytest.mark.parametrize("old, new, match", [
    ("slope_across_deg = 15.0", "slope_across_deg = 60.0", r"\$\.terrain\.slope_across_deg"),
    ('grid = ""', 'grid = ""\nbumps = 1', r"unknown field `bumps`.*\$\.terrain"),
])
def test_a_bad_terrain_is_refused_naming_file_and_field(tmp_path, old, new, match):
    shipped = (CONFIG_DIR / "scenarios/cross-slope.toml").read_text()
    assert old in shipped
    bad = tmp_path / "bad.toml"
    bad.write_text(shipped.replace(old, new, 1))
    with pytest.raises(ConfigError, match=rf"bad\.toml.*{match}"):
        load_scenario(str(bad))


def test_a_bad_patch_or_grid_is_refused_naming_it(tmp_path):
    shipped = (CONFIG_DIR / "scenarios/soft-patch.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(shipped.replace("x_max = 7.0", "x_max = 1.0"))
    with pytest.raises(ConfigError, match=r"x_min < x_max.*\$\.terrain\.patch\[0\]"):
        load_scenario(str(bad))
    moon = Patch(soil="soil/lunar_regolith_chrono.toml", x_min=0.0, x_max=1.0, y_min=0.0,
                 y_max=1.0, edge=0.0)
    with pytest.raises(ConfigError, match=r"gravity.*\$\.terrain\.patch\[0\]\.soil"):
        TerrainMap.build(msgspec.structs.replace(FLAT, patch=[moon]), SOIL)
    grid = tmp_path / "ragged.toml"
    grid.write_text('name = "r"\nx0 = 0.0\ny0 = 0.0\nspacing = 1.0\nheights = [[0.0, 0.0, 0.0], [0.0, 0.0]]\n')
    with pytest.raises(ConfigError, match=r"ragged\.toml.*same length"):
        terrain(grid=str(grid))
    bad.write_text(shipped.split("[scenario.terrain]")[0])  # a scenario without the section
    with pytest.raises(ConfigError, match="missing required field `terrain`"):
        load_scenario(str(bad))


def test_the_view_draws_the_patches_the_contours_and_the_path_and_plots_against_it(tmp_path):
    import rerun as rr
    from rerun.chunk import RrdReader

    from schemas.messages import Pose, Truth, Twist, WheelTruth
    from services.rover import load_rover
    from services.viz.view import RerunView

    wheel = WheelTruth(slip=0.0, slip_angle=0.0, sinkage=0.015, fx=0.0, fy=0.0, fz=59.0,
                       torque=0.0, omega=5.0, entrapped=False)
    drawn = {}
    for name in ("soft-patch", "cross-slope", "s-curve"):
        scenario = load_scenario(f"scenarios/{name}.toml")
        rec = rr.RecordingStream("terrain-test", recording_id=name)
        path = tmp_path / f"{name}.rrd"
        rec.save(str(path))
        view = RerunView(rec, load_rover(), scenario=scenario)
        for k in range(3):  # 0.3 m left of a path along X (the s-curve leaves it at once)
            view.log(Truth(stamp_ns=k * 5_000_000, seq=k, pose=Pose(x=0.1 * k, y=0.3, yaw=0.0),
                           twist=Twist(vx=0.5, vy=0.0, yaw_rate=0.0, ax=0.0, ay=0.0),
                           wheels=[wheel] * 4, stuck=False, done=False))
        rec.flush()
        rec.disconnect()
        static, lateral = set(), []
        for chunk in RrdReader(str(path)).stream():
            if chunk.is_static:
                static.add(chunk.entity_path)
            elif chunk.entity_path == "/plots/lateral/y":
                batch = chunk.to_record_batch()
                column = next(n for n in batch.schema.names if n.endswith("scalars"))
                lateral += [v[0] if isinstance(v, list) else v for v in batch.column(column).to_pylist()]
        drawn[name] = static, lateral
    static, lateral = drawn["soft-patch"]
    assert {"/world/terrain/patches", "/world/terrain/path"} <= static
    assert "/world/reference" not in static  # the path replaces the line Y = 0
    assert lateral == pytest.approx([0.3] * 3)  # the cross-track error, left of the path
    static, _ = drawn["cross-slope"]
    assert "/world/terrain/contours" in static and "/world/terrain/patches" not in static
    static, lateral = drawn["s-curve"]
    assert "/world/terrain/contours" not in static and "/world/terrain/path" in static
    assert lateral[0] == pytest.approx(0.3, abs=1e-3)  # against the arc's first chord
