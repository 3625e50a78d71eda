"""The wheel-soil core: physics outcomes with numbers, table against the direct model."""

from __future__ import annotations

import math
import tomllib

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from services.config import CONFIG_DIR, ConfigError
from services.plant.params import load_vehicle
from services.plant.terramechanics import (
    PART_II_BAND, Soil, WheelGeometry, WheelTable, contact_forces, load_soil, peak_angle,
    shear_displacement, shear_slip, slip_angle, slip_ratio, wheel_forces,
)

SOIL = load_soil()  # the default, Sagamihara silica sand
LONG = WheelGeometry(radius=0.10, width=0.12, grouser_height=0.0150)   # EX1 left wheels
SHORT = WheelGeometry(radius=0.10, width=0.12, grouser_height=0.0054)  # EX1 right wheels
LOAD = 24 * 9.81 / 4
GRID = load_vehicle().table  # EX1's [table] section


@pytest.fixture(scope="module")
def table():
    return WheelTable.build(SOIL, [LONG, SHORT], GRID)


@pytest.mark.parametrize("name", sorted(p.name for p in (CONFIG_DIR / "soil").glob("*.toml")))
def test_every_soil_set_loads(name):
    soil = load_soil(f"soil/{name}")
    assert soil.name == name.removesuffix(".toml")
    f = wheel_forces(LOAD, [0.0, 0.3], 0.0, soil, LONG)
    assert np.all(np.isfinite(f.fx)) and f.fx[1] > f.fx[0]


def test_bad_soil_file_names_file_and_field(tmp_path):
    text = (CONFIG_DIR / "soil/lll_dry_sand.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\nfriction = 3.0\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*friction"):
        load_soil(bad)
    bad.write_text(text.replace("kphi = 1.528e6", 'kphi = "stiff"'))
    with pytest.raises(ConfigError, match=r"bad\.toml.*kphi"):
        load_soil(bad)
    for line, field in (("cohesion =", "cohesion"), ("shear_modulus =", "shear_modulus"),
                        ("density =", "density")):  # bounded: a negative modulus is refused
        old = next(x for x in text.splitlines() if x.startswith(line))
        bad.write_text(text.replace(old, f"{line} -1.0"))
        with pytest.raises(ConfigError, match=rf"bad\.toml.*\$\.{field}`"):
            load_soil(bad)
    old = next(x for x in text.splitlines() if x.startswith("gravity ="))
    bad.write_text(text.replace(old, ""))  # every field is the file's: none defaulted
    with pytest.raises(ConfigError, match=r"bad\.toml.*missing required field `gravity`"):
        load_soil(bad)


def test_slip_definitions_and_regularisation():
    # driving (R w - v) / R w, braking (R w - v) / v, both in [-1, 1]
    assert slip_ratio(1.0, 0.8) == pytest.approx(0.2)
    assert slip_ratio(0.8, 1.0) == pytest.approx(-0.2)
    assert slip_ratio(1.0, 0.0) == 1.0 and slip_ratio(0.0, 1.0) == -1.0
    assert slip_ratio(0.0, 0.0) == 0.0
    assert slip_ratio(-1.0, 1.0) == -1.0  # spinning backwards while moving forward
    # continuous through zero speed: tiny speeds give tiny slips
    assert abs(slip_ratio(1e-5, 0.0, eps=1e-3)) < 0.011
    # derivatives match finite differences on both branches
    for vr, v in ((1.0, 0.8), (0.8, 1.0), (0.0005, -0.0003)):
        s, d_vr, d_v = slip_ratio(vr, v, 1e-3, derivatives=True)
        h = 1e-7
        assert d_vr == pytest.approx((slip_ratio(vr + h, v, 1e-3) - s) / h, rel=1e-4)
        assert d_v == pytest.approx((slip_ratio(vr, v + h, 1e-3) - s) / h, rel=1e-4)
    assert slip_angle(1.0, 1.0) == pytest.approx(math.pi / 4)
    assert slip_angle(0.0, 0.0) == 0.0
    assert slip_angle(-1.0, 0.1) == pytest.approx(slip_angle(1.0, 0.1))


def test_drawbar_pull_rises_with_slip_negative_at_zero_and_braking():
    s = np.linspace(-0.6, 0.4, 11)   # beyond ~0.45, slip-sinkage makes the pull fall again
    for wheel in (LONG, SHORT):
        f = wheel_forces(LOAD, s, 0.0, SOIL, wheel)
        assert np.all(np.diff(f.fx) > 0)                     # monotone in slip
        at0 = wheel_forces(LOAD, 0.0, 0.0, SOIL, wheel).fx
        assert -0.2 * LOAD < at0 < -0.02 * LOAD              # motion resistance at s = 0
        assert np.all(f.fx[s <= 0] < 0)                      # braking: negative pull
        assert f.fx[-1] > 0.2 * LOAD                         # driving: real traction
        assert np.all(np.diff(f.torque) > 0)                 # torque rises with slip


def test_sinkage_grows_with_load_and_with_slip():
    z_load = wheel_forces(np.array([20.0, 40.0, 60.0, 90.0, 120.0]), 0.2, 0.0, SOIL, LONG).sinkage
    assert np.all(np.diff(z_load) > 0)
    assert 0.005 < z_load[2] < 0.04                          # cm-scale at the nominal load
    z_slip = wheel_forces(LOAD, np.array([0.0, 0.2, 0.4, 0.6, 0.8]), 0.0, SOIL, LONG).sinkage
    assert np.all(np.diff(z_slip) > 0)
    assert z_slip[-1] > 1.3 * z_slip[0]                      # slip-sinkage digs the wheel in


SLIP_SETS = {k: load_soil(f"soil/sagamihara_silica_sand_{k}.toml") for k in ("low", "high")}


def _sinkage_ratio(soil, s):
    """z(s) / z(0) of EX1's two wheels at their static load (the direct model, 24 points)."""
    s = np.asarray(s, dtype=float)
    return np.stack([wheel_forces(LOAD, np.concatenate([[0.0], s]), 0.0, soil, w, 24).sinkage
                     for w in (LONG, SHORT)])[:, 1:] / np.stack(
        [wheel_forces(LOAD, 0.0, 0.0, soil, w, 24).sinkage for w in (LONG, SHORT)])[:, None]


def test_slip_sinkage_low_set_is_lyasko():
    # Lyasko 2010: z(s) = z(0) (1 + s) / (1 - 0.5 s), the low set's source
    s = np.array([0.1, 0.2, 0.3, 0.4, 0.6])
    np.testing.assert_allclose(_sinkage_ratio(SLIP_SETS["low"], s),
                               np.broadcast_to((1 + s) / (1 - 0.5 * s), (2, 5)), rtol=0.04)


def test_slip_sinkage_high_set_is_several_fold():
    # Ding et al. 2011 (lugged wheels): about 3.1 x the static sinkage at s = 0.4, 3.5 x at 0.6
    ratio = _sinkage_ratio(SLIP_SETS["high"], [0.4, 0.6])
    assert np.all((ratio[:, 0] > 2.5) & (ratio[:, 0] < 3.2))
    assert np.all((ratio[:, 1] > 3.3) & (ratio[:, 1] < 3.8))
    assert np.all(ratio > _sinkage_ratio(SLIP_SETS["low"], [0.4, 0.6]))     # brackets


def test_slip_sinkage_on_driving_slip_only_and_sets_differ_only_in_n1():
    for soil in SLIP_SETS.values():
        assert msgspec.structs.replace(soil, name=SOIL.name, n1=SOIL.n1) == SOIL
        z = wheel_forces(LOAD, np.array([0.0, -0.3, -0.9]), 0.0, soil, LONG, 24).sinkage
        ref = wheel_forces(LOAD, np.array([0.0, -0.3, -0.9]), 0.0,
                           msgspec.structs.replace(soil, n1=0.0), LONG, 24).sinkage
        np.testing.assert_array_equal(z, ref)                # braking: n = n0
    assert SOIL == msgspec.structs.replace(SLIP_SETS["low"], name=SOIL.name)   # the default


PATCH_SETS = {k: load_soil(f"soil/loose_sand_robomech2020_{k}.toml") for k in ("low", "high")}


def test_the_patch_sands_sets_are_the_same_two_laws_fitted_on_it():
    # the loose sand of the soft patches: n1 fitted as for the field sand, so each set is one
    # law (Lyasko 2010 low, Ding et al. 2011 high) on every soil, not one n1 borrowed across soils
    s = np.array([0.1, 0.2, 0.3, 0.4])
    lyasko = (1 + s) / (1 - 0.5 * s)
    np.testing.assert_allclose(_sinkage_ratio(PATCH_SETS["low"], s),
                               np.broadcast_to(lyasko, (2, 4)), rtol=0.04)
    high = _sinkage_ratio(PATCH_SETS["high"], [0.4, 0.6])
    assert np.all((high[:, 0] > 2.4) & (high[:, 0] < 3.2) & (high[:, 1] > 3.0))  # Ding 2010: 3-7x
    assert np.all(high > _sinkage_ratio(PATCH_SETS["low"], [0.4, 0.6]))
    loose = load_soil("soil/loose_sand_robomech2020.toml")
    for soil in PATCH_SETS.values():
        assert msgspec.structs.replace(soil, name=loose.name, n1=loose.n1) == loose
    assert loose == msgspec.structs.replace(PATCH_SETS["low"], name=loose.name)   # the default
    # the same law gives another slope on another soil: borrowing the field's n1 would not do
    assert PATCH_SETS["low"].n1 > 1.3 * SLIP_SETS["low"].n1


def test_reece_form_is_bekker_at_zero_slip_and_softer_when_driven():
    # at s <= 0 sigma = (kc/b + kphi) z^n0 exactly (Bekker); driven, (z/b)^(n1 s) < 1 softens
    z, s = 0.015, 0.4
    c0 = contact_forces(z, 0.0, 0.0, SOIL, LONG)
    bekker = msgspec.structs.replace(SOIL, n1=0.0)
    assert float(c0.fz) == pytest.approx(float(contact_forces(z, 0.0, 0.0, bekker, LONG).fz))
    ratio = float(contact_forces(z, s, 0.0, SOIL, LONG).fz) / float(
        contact_forces(z, s, 0.0, bekker, LONG).fz)
    assert 0.3 < ratio < 0.9                                 # (z/b)^(n1 s) < 1: softer


def test_long_grousers_pull_more_at_equal_slip():
    s = np.array([0.05, 0.1, 0.2, 0.4, 0.6])
    long, short = (wheel_forces(LOAD, s, 0.0, SOIL, w).fx for w in (LONG, SHORT))
    assert np.all(long - short > 1.0)                        # N, at every slip


def test_lateral_force_opposes_slip_angle_and_grows():
    beta = np.radians([1.0, 3.0, 10.0, 30.0])
    fy = wheel_forces(LOAD, 0.1, beta, SOIL, LONG).fy
    assert np.all(fy < 0) and np.all(np.diff(fy) < 0)
    assert -0.9 * LOAD < fy[-1] < -0.2 * LOAD
    mirrored = wheel_forces(LOAD, 0.1, -beta, SOIL, LONG).fy
    np.testing.assert_allclose(mirrored, -fy, rtol=1e-9)
    assert wheel_forces(LOAD, 0.1, 0.0, SOIL, LONG).fy == 0.0


def test_wheel_in_the_air_has_no_forces(table):
    for fz in (0.0, -50.0):
        f = wheel_forces(fz, 0.5, 0.3, SOIL, LONG)
        assert (f.fx, f.fy, f.torque, f.sinkage) == (0.0, 0.0, 0.0, 0.0)
        t = table.lookup(fz, 0.5, 0.3)
        assert (t.fx, t.fy, t.torque, t.sinkage) == (0.0, 0.0, 0.0, 0.0)


def test_continuous_across_driving_braking_boundary(table):
    s = np.array([-1e-4, 0.0, 1e-4])
    for f in (wheel_forces(LOAD, s, 0.02, SOIL, LONG), table.lookup(LOAD, s, 0.02)):
        for k in ("fx", "fy", "torque", "sinkage"):
            assert np.ptp(getattr(f, k)) < 0.05 * (1 if k != "sinkage" else 1e-2), k


finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(fz=finite, s=finite, beta=finite)
def test_table_finite_for_any_finite_input(table, fz, s, beta):
    f = table.lookup(fz, np.clip(s, -1, 1), beta, geometry=1)
    assert all(math.isfinite(float(getattr(f, k))) for k in f._fields)


@settings(max_examples=30, deadline=None)
@given(fz=st.floats(-10, 500), s=st.floats(-1, 1), beta=st.floats(-1.6, 1.6),
       z=st.floats(0, 0.2))
def test_direct_model_finite(fz, s, beta, z):
    f = wheel_forces(fz, s, beta, SOIL, SHORT)
    c = contact_forces(z, s, beta, SOIL, SHORT)
    assert all(np.isfinite(v) for v in (*f, *c))


def test_table_matches_direct_model(table):
    """Tolerance: |dfx| <= 2.5 N, |dT| <= 0.25 N m (both in the heavy-skid, heavy-load corner,
    where a skidding wheel drags 60-90 N), |dfy| <= 1.5 N (RMS <= 0.25 N), |dz| <= 3 mm,
    over loads 5-150 N, |s| <= 0.9, |beta| <= 60 deg."""
    rng = np.random.default_rng(7)
    n = 500
    fz = rng.uniform(5, 150, n)
    s = rng.uniform(-0.9, 0.9, n)
    beta = rng.uniform(-1.05, 1.05, n) * rng.integers(0, 2, n)   # half at beta = 0
    for g, wheel in enumerate((LONG, SHORT)):
        d = wheel_forces(fz, s, beta, SOIL, wheel, n_gauss=24)
        t = table.lookup(fz, s, beta, geometry=g)
        err = {k: np.abs(getattr(t, k) - getattr(d, k)) for k in d._fields}
        assert err["fx"].max() < 2.5 and err["fy"].max() < 1.5
        assert np.sqrt(np.mean(err["fx"] ** 2)) < 0.25 and np.sqrt(np.mean(err["fy"] ** 2)) < 0.2
        assert err["torque"].max() < 0.25 and err["sinkage"].max() < 3e-3


def test_table_slopes_are_derivatives(table):
    fz, s, ab = 55.0, np.array([-0.3, 0.07, 0.4]), np.array([0.0, 0.02, 0.3])
    v = table.lookup_slopes(fz, s, ab, 0)
    h = 1e-7
    ds = (table.lookup_slopes(fz, s + h, ab, 0)[..., 0, :] - v[..., 0, :]) / h
    db = (table.lookup_slopes(fz, s, ab + h, 0)[..., 0, :] - v[..., 0, :]) / h
    np.testing.assert_allclose(v[..., 1, :], ds, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(v[..., 2, :], db, rtol=1e-4, atol=1e-6)


def test_shear_displacement_closed_form_both_branches():
    R, thf = LONG.rolling_radius, 0.5
    # at theta = 0: driving v/(R w) = 1 - s, braking v/(R w) = 1/(1 + s)
    assert shear_displacement(0.0, thf, 0.2, R) == pytest.approx(R * (thf - 0.8 * math.sin(thf)))
    assert shear_displacement(0.0, thf, -0.2, R) == pytest.approx(R * (thf - math.sin(thf) / 0.8))
    th = 0.3
    assert shear_displacement(th, thf, -0.5, R) == pytest.approx(
        R * ((thf - th) - (math.sin(thf) - math.sin(th)) / 0.5))
    # the braked wheel's shear reverses inside the contact: j > 0 at the entry, < 0 behind
    th = np.linspace(0.0, thf, 200)
    j = shear_displacement(th, thf, -0.1, R)
    assert j[-2] > 0 and j[0] < 0
    # Wong & Reece part II (beyond the blend band), k = 1/(1 + s), theta_n = 0.2:
    # rear j_r = R[(th_n - th) - k(sin th_n - sin th)], front j_f = R k[(th_f - th)(sin th_f -
    # sin th_n)/(th_f - th_n) - (sin th_f - sin th)]: both zero at th_n, j_f zero at th_f
    thn, s = 0.2, -0.3
    k = 1 / (1 + s)
    at = lambda x, slip=s: float(shear_displacement(x, thf, slip, R, theta_m=thn))
    assert at(thn) == pytest.approx(0.0, abs=1e-15) and at(thf) == pytest.approx(0.0, abs=1e-15)
    assert at(thn - 1e-9) == pytest.approx(0.0, abs=1e-9)          # continuous at theta_n
    for x in (0.0, 0.1):
        assert at(x) == pytest.approx(R * ((thn - x) - k * (math.sin(thn) - math.sin(x))))
        assert at(x) < 0                                             # rear: braking shear
    for x in (0.3, 0.45):
        assert at(x) == pytest.approx(R * k * ((thf - x) * (math.sin(thf) - math.sin(thn))
                                                / (thf - thn) - (math.sin(thf) - math.sin(x))))
        assert at(x) > 0                                             # front: forward
    # blended with part I over [-PART_II_BAND, 0]: half way at half the band
    half = -PART_II_BAND / 2
    p1 = float(shear_displacement(0.1, thf, half, R))
    p2 = R * ((thn - 0.1) - (math.sin(thn) - math.sin(0.1)) / (1 + half))
    assert at(0.1, half) == pytest.approx(0.5 * (p1 + p2))
    assert at(0.1, -PART_II_BAND) == pytest.approx(
        R * ((thn - 0.1) - (math.sin(thn) - math.sin(0.1)) / (1 - PART_II_BAND)))
    assert at(0.1, -1e-12) == pytest.approx(float(shear_displacement(0.1, thf, 0.0, R)))
    # locked wheel: finite, fully mobilised (huge |j|), zero at the entry; no NaN
    locked = shear_displacement(th, thf, -1.0, R)
    assert np.all(np.isfinite(locked)) and locked[-1] == 0.0 and locked[0] < -1e6 * R
    # continuous with equal slope at s = 0
    h = 1e-6
    jp, j0, jn = (shear_displacement(0.1, thf, x, R) for x in (h, 0.0, -h))
    assert (jp - j0) / h == pytest.approx((j0 - jn) / h, rel=1e-4)


def test_peak_angle_wong_reece_towed():
    thf = 0.6
    a = math.pi / 4 - math.radians(SOIL.friction_angle_deg) / 2
    s = -0.1
    th_n = peak_angle(thf, s, SOIL)
    # Wong-Reece II: tan(pi/4 - phi/2) = (cos theta_n - (1 + s)) / sin theta_n
    assert math.tan(a) == pytest.approx((math.cos(th_n) - (1 + s)) / math.sin(th_n))
    assert peak_angle(thf, 0.0, SOIL) == pytest.approx(SOIL.c1 * thf)          # continuous
    assert peak_angle(thf, -1e-3, SOIL) == pytest.approx(SOIL.c1 * thf)        # held at c1
    assert peak_angle(thf, -1.0, SOIL) == pytest.approx((SOIL.c1 + SOIL.c2) * thf)
    assert peak_angle(thf, 0.5, SOIL) == pytest.approx((SOIL.c1 + 0.5 * SOIL.c2) * thf)


def _trapezoid_forces(z, s, soil, wheel, n=2000):
    """Independent oracle: the braked/driven stress model integrated on 2000 points."""
    r, b, R = wheel.radius, wheel.width, wheel.rolling_radius
    thf = math.acos(1 - z / r)
    q = (1 - s) if s >= 0 else 1 / (1 + s)                      # v / (R w)
    if s >= 0:
        thm = (soil.c1 + soil.c2 * s) * thf
    else:
        a = math.pi / 4 - math.radians(soil.friction_angle_deg) / 2
        thn = min(math.acos((1 + s) * math.cos(a)) - a, thf)       # Wong-Reece II theta_n
        thm = min(max(thn, soil.c1 * thf), (soil.c1 + soil.c2) * thf)  # the held stress peak
    nexp = soil.n0 + soil.n1 * max(s, 0.0)                      # Ding: driving slip only
    th = np.linspace(0.0, thf, n)
    th_eq = np.where(th < thm, thf - th / thm * (thf - thm), th)
    depth = r * (np.cos(th_eq) - math.cos(thf))
    sigma = (soil.kc / b + soil.kphi) * b ** soil.n0 * (depth / b) ** nexp   # Reece's form
    j = R * ((thf - th) - q * (math.sin(thf) - np.sin(th)))        # part I
    if s < 0:                                                        # part II, blended
        rear = R * ((thn - th) - q * (math.sin(thn) - np.sin(th)))
        front = R * q * ((thf - th) * (math.sin(thf) - math.sin(thn)) / max(thf - thn, 1e-300)
                         - (math.sin(thf) - np.sin(th)))
        w = min(-s / PART_II_BAND, 1.0)
        j = (1 - w) * j + w * np.where(th < thn, rear, front)
    tau = (soil.cohesion + sigma * math.tan(math.radians(soil.friction_angle_deg))) * \
        (1 - np.exp(-np.abs(j) / soil.shear_modulus)) * np.sign(j)
    trap = lambda y: float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(th)))
    fz = b * trap(r * sigma * np.cos(th) + R * tau * np.sin(th))
    fx = b * trap(R * tau * np.cos(th) - r * sigma * np.sin(th))
    return fz, fx, R * R * b * trap(tau)


@pytest.mark.parametrize("s", [0.2, -0.02, -0.05, -0.2, -0.6])
def test_force_integrals_match_trapezoid_oracle(s):
    z = 0.02
    fz, fx, torque = _trapezoid_forces(z, s, SOIL, LONG)
    c = contact_forces(z, s, 0.0, SOIL, LONG, n_gauss=48)
    assert float(c.fz) == pytest.approx(fz, rel=2e-3)
    assert float(c.fx) == pytest.approx(fx, rel=2e-3, abs=0.05)
    assert float(c.torque) == pytest.approx(torque, rel=2e-3, abs=5e-3)


CAL_SOIL = Soil(**tomllib.loads((CONFIG_DIR / "calibration/paper.toml").read_text())["soil"])


@pytest.mark.parametrize("soil", [SOIL, CAL_SOIL], ids=["sand", "calibrated"])
def test_braked_and_towed_wheel(soil):
    s = np.array([0.0, -0.05, -0.1, -0.3, -0.6, -0.9, -1.0])
    for wheel in (LONG, SHORT):
        f = wheel_forces(59.0, s, 0.0, soil, wheel)
        assert np.all(np.diff(f.fx) < 0)                 # drag grows with the skid
        assert np.all(f.torque[3:] < 0)                  # braked: the soil drives the wheel
        assert np.all(np.isfinite(f.fx))                 # locked: finite (bound: below)
        towed = brentq(lambda x: float(wheel_forces(59.0, x, 0.0, soil, wheel).torque),
                       -0.5, 0.0, xtol=1e-6)
        # T = 0 at a small negative slip (about -0.13 on both soils with part II: the
        # brief's |s| < 0.05 is not reached, the resistance torque at s = 0 is larger)
        assert -0.2 < towed < -0.02


@pytest.mark.parametrize("soil", [SOIL, CAL_SOIL], ids=["sand", "calibrated"])
def test_locked_wheel_drag_is_coulomb_sliding_plus_bulldozing(soil):
    """A locked wheel (s = -1) shears the soil fully: with |tau| <= c + sigma tan phi on
    every element, fx = b int(R tau cos - r sigma sin) and W = b int(r sigma cos + R tau sin)
    give drag <= (R/r) tan(phi) W + c b R int(cos + (R/r) tan(phi) sin) + (1 + (R/r)^2 tan^2
    phi) R_c, with R_c = b r int(sigma sin) the normal stress' resistance (the soil pushed ahead:
    bulldozing), equal when every element slides. R_c from the test's own 2000-point
    integration of the stress profile at the model's sinkage."""
    tphi = math.tan(math.radians(soil.friction_angle_deg))
    for wheel in (LONG, SHORT):
        f = wheel_forces(59.0, -1.0, 0.0, soil, wheel, n_gauss=48)
        r, b, R = wheel.radius, wheel.width, wheel.rolling_radius
        z = float(f.sinkage)
        thf = math.acos(1 - z / r)
        thm = (soil.c1 + soil.c2) * thf                       # the held stress peak at lock
        th = np.linspace(0.0, thf, 2000)
        th_eq = np.where(th < thm, thf - th / thm * (thf - thm), th)
        sigma = (soil.kc / b + soil.kphi) * (r * (np.cos(th_eq) - math.cos(thf))) ** soil.n0
        trap = lambda y: float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(th)))
        resistance = b * r * trap(sigma * np.sin(th))
        q = R / r
        bound = (q * tphi * 59.0 + soil.cohesion * b * R * trap(np.cos(th) + q * tphi * np.sin(th))
                 + (1 + (q * tphi) ** 2) * resistance)
        drag = -float(f.fx)
        assert drag > 59.0 * tphi                             # more than sliding on the level
        assert 0.97 * bound < drag < 1.003 * bound, (drag, bound)


def test_forces_continuous_at_zero_slip_no_jump():
    for soil in (SOIL, CAL_SOIL):
        for h in (1e-4, 1e-5):
            f = wheel_forces(59.0, np.array([-h, 0.0, h]), 0.0, soil, LONG, n_gauss=24)
            for k in ("fx", "torque", "sinkage"):
                v = getattr(f, k)
                # Lipschitz: differences shrink with h (no step), slope below 1e3 per unit slip
                assert abs(v[1] - v[0]) < 1e3 * h and abs(v[2] - v[1]) < 1e3 * h, (k, h)


def test_lateral_shear_is_the_kinematic_v_y_t():
    """Ishigami's lateral shear with the kinematics of the contact: j_y = v_y t =
    R k (theta_f - theta) tan|beta| with k = v / (R w), i.e. (v / w)(theta_f - theta) tan|beta|:
    the same for two wheels of different grouser height at the same v and w (no left/right
    asymmetry from the grousers alone), and the closed-form integral r b int(tau_y)."""
    soil = msgspec.structs.replace(SOIL, n1=0.0, c2=0.0, cohesion=0.0, density=1e-9)  # no R_b
    z, v, w, beta = 0.015, 0.5, 4.8, math.radians(8.0)
    fy = []
    for wheel in (LONG, SHORT):
        s = float(slip_ratio(w * wheel.rolling_radius, v))
        fy.append(float(contact_forces(z, s, beta, soil, wheel, n_gauss=48).fy))
        r, b = wheel.radius, wheel.width
        thf = math.acos(1 - z / r)
        thm = soil.c1 * thf
        th = np.linspace(0.0, thf, 4000)
        th_eq = np.where(th < thm, thf - th / thm * (thf - thm), th)
        sigma = (soil.kc / b + soil.kphi) * (r * (np.cos(th_eq) - math.cos(thf))) ** soil.n0
        ky = soil.shear_modulus_lateral + soil.shear_modulus_lateral_slope * beta
        tau_y = sigma * math.tan(math.radians(soil.friction_angle_deg)) * (
            1 - np.exp(-(v / w) * (thf - th) * math.tan(beta) / ky))
        y = r * b * tau_y
        assert fy[-1] == pytest.approx(-float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(th))),
                                       rel=2e-3)
    assert fy[0] == pytest.approx(fy[1], rel=1e-9)
    # braked alike: k = 1 / (1 + s), R k = v / w again
    s = [float(slip_ratio(2.0 * wh.rolling_radius, v)) for wh in (LONG, SHORT)]
    assert min(s) < -0.05
    f = [float(contact_forces(z, si, beta, soil, wh, n_gauss=48).fy)
         for si, wh in zip(s, (LONG, SHORT))]
    assert f[0] == pytest.approx(f[1], rel=1e-9)


def test_shear_radius_factor_shears_on_r_plus_lambda_h():
    """Ding's r_s = r + lambda_s h: the soil sees only v and w, so a wheel of shear radius
    r_s at slip s (measured on r + h) is the lambda_s = 1 wheel of rolling radius r_s at the
    slip s_s that the same v and w give on r_s (:func:`shear_slip`)."""
    half = msgspec.structs.replace(LONG, shear_radius_factor=0.5)
    assert half.shear_radius == pytest.approx(0.1075) and half.rolling_radius == LONG.rolling_radius
    twin = WheelGeometry(radius=0.10, width=0.12, grouser_height=0.0075)   # R = r_s
    v = 0.5
    for w in (3.0, 4.3, 4.6, 6.0):                                         # braked .. driven
        s = float(slip_ratio(w * half.rolling_radius, v))
        s_s = float(slip_ratio(w * half.shear_radius, v))
        assert float(shear_slip(s, half.rolling_radius / half.shear_radius)) == pytest.approx(s_s)
        for beta in (0.0, 0.1):
            a = contact_forces(0.015, s, beta, SOIL, half)
            b = contact_forces(0.015, s_s, beta, SOIL, twin)
            for k in ("fz", "fx", "fy", "torque"):
                assert float(getattr(a, k)) == pytest.approx(float(getattr(b, k)), rel=1e-9, abs=1e-9)
    # a wheel rolling free on r + h brakes the soil at r_s < r + h: more drag at s = 0
    assert wheel_forces(LOAD, 0.0, 0.0, SOIL, half).fx < wheel_forces(LOAD, 0.0, 0.0, SOIL, LONG).fx - 1.0
