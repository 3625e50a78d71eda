"""A sweep spec (configs/sweeps/*.toml): a base setup and the parameters to vary. Pure.

A spec names a base scenario (and optionally a controller and a sensors file) and a list of
``[[param]]`` tables, each a *path* into one part of the setup and the values it takes::

    [sweep]
    name = "kp-cohesion"
    scenario = "scenarios/paper.toml"  # the base setup (its rover, soil, calibration)
    controller = "controller.toml"     # optional (default configs/controller.toml)
    sensors = "sensors.toml"           # optional (default configs/sensors.toml)
    method = "lhs"                     # grid | lhs | random
    samples = 16                       # lhs / random: points drawn over the `range` params
    seed = 0                           # the sampler's seed (and the cross-check's pick)
    seeds = [0, 1]                     # trial seeds (soil field and sensor noise); or
                                       # replicates = N (seeds first_seed .. first_seed+N-1)
    batch_size = 8                     # trials stepped together in one task

    [[param]]
    name = "controller.kp"             # <part>.<field path>
    range = [0.5, 6.0]                 # sampled (lhs / random); grid: with count = N

    [[param]]
    name = "controller.mode"
    values = ["decel", "kinematic"]    # a factor: every point is run with each value

    [[param]]                          # a factor with paths that move with it: the i-th
    name = "scenario.soil"             # value of each `together` path goes with the i-th value
    values = ["soil/a_low.toml", "soil/a_high.toml"]
    together = { "scenario.terrain.patch.0.soil" = ["soil/b_low.toml", "soil/b_high.toml"] }

A path is ``<part>.<field>[.<field> ...]`` (list items by index: ``rover.wheel.0.radius``);
the parts are :data:`TARGETS`: ``scenario`` (the ``[scenario]`` section: distance_m,
start_yaw, soil_variation, soil, rover, calibration, ...), ``soil`` (the soil the scenario
runs, after its calibration: cohesion, friction_angle_deg, shear_modulus, ...), ``grouser``
(the rover file's ``[grouser]`` factors, after the calibration's), ``rover`` (any value of
the rover file: body.mass, motor.kp, ...), ``controller`` (mode, kp, theta_db, v_ref,
v_min, ...) and ``sensors``. Terrain (issue 16) enters the same way: fields of the scenario
are ``scenario.<path>`` already; a new part of the setup is one more entry in TARGETS.

Expansion: the ``values`` params (and, for ``grid``, ``range`` + ``count``) are crossed as a
full factorial, in spec order (the first varies slowest); for ``lhs`` / ``random`` the
``range`` params are drawn ``samples`` times (Latin hypercube: scipy.stats.qmc, or
uniform; ``log = true`` for log-uniform) and every factor combination gets the same draws.
Every point is run with every trial seed. Everything is deterministic for the spec.

Resolution: a trial's setup (:class:`Setup`) is the base with its point applied, each part
decoded again through its msgspec Struct, so every bound and cross-check of the config
files holds. When the spec is loaded, every param path must exist and every value must fit
its field's type and bounds (a negative cohesion is a ConfigError naming the spec, the
param and the field before anything runs); what only a combination can break (a v_ref
below a varied v_min, above the rover's top speed, a soil file that does not exist) makes
the trials of that point failed trials, each with its error.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from pathlib import Path
from types import UnionType
from typing import Annotated, Any, Literal, NamedTuple, Sequence, Union, get_args, get_origin

import msgspec
import numpy as np
from msgspec import Meta

from services.config import (ConfigError, NonNegativeInt, config_path, from_dict,
                             load_config)
from services.controller.core import ControllerConfig, check_top_speed, load_controller_config
from services.lab.closed_loop import TrialSpec
from services.plant.calibration import plant_inputs
from services.plant.params import VehicleParams
from services.plant.scenario import Scenario, load_scenario
from services.plant.terramechanics import Soil
from services.sensors.config import SensorsConfig

__all__ = ["Target", "TARGETS", "Param", "SweepSection", "SweepSpec", "Setup", "Trial",
           "SweepFile", "load_spec", "spec_from_dict", "expand", "resolve", "points", "trial_seeds",
           "param_names", "setup_digest"]


class Target(NamedTuple):
    """A part of the setup a param path can reach: the Setup field and the path prefix
    inside it."""

    part: str
    prefix: tuple[str, ...]
    what: str


TARGETS: dict[str, Target] = {
    "scenario": Target("scenario", (), "the scenario's [scenario] section"),
    "soil": Target("soil", (), "the soil the scenario runs (after its calibration)"),
    "grouser": Target("params", ("grouser",), "the rover file's [grouser] factors (after the "
                                              "calibration's)"),
    "rover": Target("params", (), "the rover file (body, wheel, motor, suspension, ...)"),
    "controller": Target("controller", (), "the controller config's [controller] section"),
    "sensors": Target("sensors", (), "the sensors config"),
}
# Applied in this order: the scenario first (it chooses the rover, soil and calibration the
# other parts start from).
_ORDER = ("scenario", "params", "soil", "controller", "sensors")

ParamName = Annotated[str, Meta(pattern=r"^[a-z_]+(\.[A-Za-z0-9_]+)+$")]
Value = float | int | str | bool
# Chosen bounds: a sweep of more than a million points or trial seeds, or batches of more
# than 4096 trials, is a typo (the spec is expanded in memory).
Samples = Annotated[int, Meta(ge=1, le=1_000_000)]
Batch = Annotated[int, Meta(ge=1, le=4096)]
Finite = Annotated[float, Meta(ge=-1e300, le=1e300)]


class Param(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One varied parameter: ``values`` (a factor), or ``range = [lo, hi]`` (sampled by
    lhs / random; for grid with ``count`` points, geometric with ``log``); ``unit``: its
    unit, for the report (optional); ``together``: other paths of a factor that take their
    i-th value with its i-th (one more column each; not crossed)."""

    name: ParamName
    values: Annotated[list[Value], Meta(min_length=1, max_length=100_000)] | None = None
    range: Annotated[list[Finite], Meta(min_length=2, max_length=2)] | None = None
    count: Annotated[int, Meta(ge=1, le=100_000)] | None = None
    log: bool = False
    unit: Annotated[str, Meta(max_length=32)] = ""  # shown on the report's axes, e.g. "Pa"
    together: dict[ParamName, list[Value]] | None = None  # paths set with ``values``, index by index


class SweepSection(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The ``[sweep]`` section."""

    name: Annotated[str, Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    scenario: str
    method: Literal["grid", "lhs", "random"]
    controller: str = "controller.toml"
    sensors: str = "sensors.toml"
    samples: Samples | None = None
    seed: NonNegativeInt = 0
    seeds: Annotated[list[NonNegativeInt], Meta(min_length=1, max_length=1_000_000)] | None = None
    replicates: Samples | None = None
    first_seed: NonNegativeInt = 0
    batch_size: Batch = 8


class SweepFile(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A spec file as written: ``[sweep]`` and the ``[[param]]`` tables."""

    sweep: SweepSection
    param: list[Param] = []


class SweepSpec(msgspec.Struct, kw_only=True, frozen=True):
    """A loaded spec: the file's sections and ``origin``, which names it in errors."""

    sweep: SweepSection
    param: list[Param]
    origin: str

    def to_dict(self) -> dict:
        """The spec as its file would hold it (the manifest records this)."""
        return msgspec.to_builtins(SweepFile(sweep=self.sweep, param=self.param))

    def same_as(self, recorded: dict | None) -> bool:
        """Whether a spec recorded by :meth:`to_dict` (a manifest's, perhaps of a version
        without a later optional field) is this one."""
        try:
            return msgspec.convert(recorded, SweepFile) == SweepFile(sweep=self.sweep, param=self.param)
        except msgspec.ValidationError:
            return False


class Setup(msgspec.Struct, frozen=True):
    """Everything one trial runs, but its seed: the scenario, the rover file and soil the
    plant runs (calibration applied), the controller and the sensors config."""

    scenario: Scenario
    params: VehicleParams
    soil: Soil
    controller: ControllerConfig
    sensors: SensorsConfig


class Trial(msgspec.Struct, frozen=True):
    """One trial of a sweep: its index, point (index of its parameter combination), seed,
    the point's values by param name, a content key (a hash of its whole setup and seed:
    what resume matches), and its setup or the error that refused it."""

    index: int
    point: int
    seed: int
    values: dict[str, Any]
    key: str
    setup: Setup | None
    error: str = ""

    @property
    def spec(self) -> TrialSpec:
        """The closed loop's TrialSpec of this trial."""
        return TrialSpec(self.setup.controller.mode, self.setup.controller.v_ref, self.seed)


def load_spec(path: str | Path) -> SweepSpec:
    """A spec file (a path, or a name under configs/, e.g. ``sweeps/kp-cohesion.toml``),
    checked: every param path exists, every value is valid alone against the base."""
    file = config_path(path)
    spec = load_config(file, SweepFile)
    return _checked(SweepSpec(sweep=spec.sweep, param=spec.param, origin=str(file)))


def spec_from_dict(data: dict, origin: str = "sweep spec") -> SweepSpec:
    """A spec from a dict (the TOML file's content), checked as :func:`load_spec` does."""
    spec = from_dict(data, SweepFile, origin)
    return _checked(SweepSpec(sweep=spec.sweep, param=spec.param, origin=origin))


def param_names(spec: SweepSpec) -> list[str]:
    """Every path a trial's point sets: the params and their ``together`` paths, in order."""
    return [name for p in spec.param for name in (p.name, *(p.together or {}))]


def trial_seeds(spec: SweepSpec) -> list[int]:
    s = spec.sweep
    if s.seeds is not None:
        return list(s.seeds)
    return list(range(s.first_seed, s.first_seed + s.replicates))


def _fail(spec: SweepSpec, where: str, message: str) -> ConfigError:
    return ConfigError(f"{spec.origin}: {where}: {message}")


def _checked(spec: SweepSpec) -> SweepSpec:
    s = spec.sweep
    if (s.seeds is None) == (s.replicates is None):
        raise _fail(spec, "[sweep]", "give exactly one of `seeds` (a list) and `replicates`")
    if s.method == "grid" and s.samples is not None:
        raise _fail(spec, "[sweep] samples", "is for lhs / random (a grid has its values)")
    if s.method != "grid" and s.samples is None:
        raise _fail(spec, "[sweep] samples", f"method {s.method} needs `samples`")
    names = param_names(spec)
    for i, p in enumerate(spec.param):
        where = f"[[param]] {i} `{p.name}`"
        if names.count(p.name) > 1:
            raise _fail(spec, where, "is varied twice")
        for name, values in (p.together or {}).items():
            if names.count(name) > 1:
                raise _fail(spec, where, f"`together` path `{name}` is varied twice")
            if p.values is None or len(values) != len(p.values):
                raise _fail(spec, where, f"`together` path `{name}` needs one value per value "
                                         f"of `values` ({len(p.values or [])})")
            if name.split(".")[0] not in TARGETS:
                raise _fail(spec, where, f"`together` path `{name}`: no such part")
        if p.name.split(".")[0] not in TARGETS:
            raise _fail(spec, where, f"no such part `{p.name.split('.')[0]}` (one of "
                                     f"{', '.join(TARGETS)})")
        if p.name in ("scenario.seed", "sensors.seed"):
            raise _fail(spec, where, "the seed of a trial is [sweep] `seeds` / `replicates` "
                                     "(it goes to the plant and the sensors alike)")
        if (p.values is None) == (p.range is None):
            raise _fail(spec, where, "give exactly one of `values` and `range`")
        if p.range is not None:
            lo, hi = p.range
            if not lo < hi:
                raise _fail(spec, where, f"range [{lo:g}, {hi:g}] is empty (lo < hi)")
            if p.log and lo <= 0:
                raise _fail(spec, where, "a log range needs lo > 0")
            if s.method == "grid" and p.count is None:
                raise _fail(spec, where, "a grid range needs `count` (points on it)")
            if s.method != "grid" and p.count is not None:
                raise _fail(spec, where, f"`count` is for grid ranges ({s.method} draws "
                                         "`samples` points)")
        elif p.count is not None or p.log:
            raise _fail(spec, where, "`count` and `log` go with `range`")
    base = _base(spec)
    for i, p in enumerate(spec.param):  # each value against its field's type and bounds
        paths = {p.name: p.values if p.values is not None else p.range} | (p.together or {})
        for name, values in paths.items():
            where = f"{spec.origin}: [[param]] {i} `{name}`"
            part, path = _split(name)
            struct = _part(base, part)
            _lookup(msgspec.to_builtins(struct), path, name, where)  # the field exists
            type_ = _field_type(type(struct), path)
            for value in values:
                try:
                    msgspec.convert(_cast(type_, value), type_, strict=True)
                except msgspec.ValidationError as exc:
                    raise ConfigError(f"{where} = {value!r}: {exc}") from None
    n_points = math.prod(len(v) for v in _factor_values(spec).values()) * (s.samples or 1)
    if n_points * len(trial_seeds(spec)) > 10_000_000:
        raise _fail(spec, "[sweep]", f"{n_points} points x {len(trial_seeds(spec))} seeds is "
                                     "more than 10 million trials")
    return spec


class _Base(NamedTuple):
    scenario: Scenario
    controller: ControllerConfig
    sensors: SensorsConfig


def _base(spec: SweepSpec) -> _Base:
    s = spec.sweep
    return _Base(load_scenario(s.scenario), load_controller_config(s.controller),
                 load_config(s.sensors, SensorsConfig))


_INPUTS: dict[tuple[str, str, str], tuple[VehicleParams, Soil]] = {}


def _inputs(scenario: Scenario) -> tuple[VehicleParams, Soil]:
    """plant_inputs, once per (rover, soil, calibration) choice of the scenario (what it
    reads; a scenario holds lists, so it is no cache key itself)."""
    key = (scenario.rover, scenario.soil, scenario.calibration)
    if key not in _INPUTS:
        if len(_INPUTS) >= 64:
            _INPUTS.clear()
        _INPUTS[key] = plant_inputs(scenario)
    return _INPUTS[key]


def _split(name: str) -> tuple[str, tuple[str, ...]]:
    head, *rest = name.split(".")
    target = TARGETS[head]
    return target.part, target.prefix + tuple(rest)


def _lookup(data, path: Sequence[str], name: str, origin: str = "sweep spec"):
    node = data
    for k in path:
        if isinstance(node, list) and k.isdigit() and int(k) < len(node):
            node = node[int(k)]
        elif isinstance(node, dict) and k in node:
            node = node[k]
        else:
            raise ConfigError(f"{origin}: `{name}` has no field `{k}`")
    return node


def _part(base: _Base, part: str):
    """The base struct of a part (the rover file and soil: the base scenario's)."""
    if part in ("params", "soil"):
        return _inputs(base.scenario)[part == "soil"]
    return getattr(base, part)


def _unwrap(type_):
    """A field's type without Annotated bounds and without ``| None``."""
    while True:
        if get_origin(type_) is Annotated:
            type_ = get_args(type_)[0]
        elif get_origin(type_) in (Union, UnionType):
            args = [a for a in get_args(type_) if a is not type(None)]
            if len(args) != 1:
                return type_
            type_ = args[0]
        else:
            return type_


def _field_type(struct_type, path: Sequence[str]):
    """The declared type (with its bounds) of the field at ``path`` in ``struct_type``."""
    type_ = struct_type
    for k in path:
        bare = _unwrap(type_)
        if isinstance(bare, type) and issubclass(bare, msgspec.Struct):
            type_ = {f.name: f.type for f in msgspec.structs.fields(bare)}[k]
        elif get_origin(bare) is list:
            type_ = get_args(bare)[0]
        else:
            return Any
    return type_


def _cast(type_, value):
    """A drawn float as an int where the field is an int (a count)."""
    if isinstance(value, float) and _unwrap(type_) is int:
        return int(round(value))
    return value


def _typed(base: _Base, name: str, value):
    part, path = _split(name)
    return _cast(_field_type(type(_part(base, part)), path), value)


def _replace(struct, changes: dict[tuple[str, ...], Any], origin: str):
    data = msgspec.to_builtins(struct)
    for path, value in changes.items():
        node = _lookup(data, path[:-1], ".".join(path), origin)
        last = path[-1]
        if isinstance(node, list) and last.isdigit() and int(last) < len(node):
            node[int(last)] = value
        elif isinstance(node, dict) and last in node:
            node[last] = value
        else:
            raise ConfigError(f"{origin}: `{'.'.join(path)}` has no field `{last}`")
    return from_dict(data, type(struct), origin)


def _apply(base: _Base, point: dict[str, Any], where: str) -> Setup:
    """The base with ``point`` applied, every part decoded again; errors name ``where``."""
    by_part: dict[str, dict] = {}
    for name, value in point.items():
        part, path = _split(name)
        by_part.setdefault(part, {})[path] = value
    scenario = base.scenario
    if "scenario" in by_part:
        scenario = _replace(scenario, by_part["scenario"], where)
    params, soil = _inputs(scenario)
    if "params" in by_part:
        params = _replace(params, by_part["params"], where)
    if "soil" in by_part:
        soil = _replace(soil, by_part["soil"], where)
    controller = base.controller
    if "controller" in by_part:
        controller = _replace(controller, by_part["controller"], where)
    sensors = base.sensors
    if "sensors" in by_part:
        sensors = _replace(sensors, by_part["sensors"], where)
    check_top_speed(controller, params.layout, where, f"rover {params.name}")
    return Setup(scenario, params, soil, controller, sensors)


def resolve(spec: SweepSpec, point: dict[str, Any]) -> Setup:
    """The setup of one point (a dict param name -> value); a ConfigError if the configs
    refuse it."""
    base = _base(spec)
    return _apply(base, {k: _typed(base, k, v) for k, v in point.items()},
                  f"{spec.origin}: point {point}")


def _factor_values(spec: SweepSpec) -> dict[str, list]:
    """Each factor's values; a factor with ``together`` paths takes dicts (path -> value)."""
    out = {}
    for p in spec.param:
        if p.values is not None and p.together:
            out[p.name] = [{p.name: v} | {name: values[i] for name, values in p.together.items()}
                           for i, v in enumerate(p.values)]
        elif p.values is not None:
            out[p.name] = list(p.values)
        elif spec.sweep.method == "grid":
            lo, hi = p.range
            grid = np.geomspace(lo, hi, p.count) if p.log else np.linspace(lo, hi, p.count)
            out[p.name] = [float(v) for v in grid]
    return out


def _draws(spec: SweepSpec) -> list[dict[str, float]]:
    s = spec.sweep
    sampled = [p for p in spec.param if p.range is not None and s.method != "grid"]
    if not sampled:
        return [{}]
    d = len(sampled)
    if s.method == "lhs":
        from scipy.stats import qmc

        unit = qmc.LatinHypercube(d, rng=np.random.default_rng(s.seed)).random(s.samples)
    else:
        unit = np.random.default_rng(s.seed).random((s.samples, d))
    rows = []
    for u in unit:
        row = {}
        for p, x in zip(sampled, u):
            lo, hi = p.range
            row[p.name] = float(lo * (hi / lo) ** x) if p.log else float(lo + (hi - lo) * x)
        rows.append(row)
    return rows


def points(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every parameter combination, in order (factors crossed, first slowest; draws last),
    each a dict in the order of :func:`param_names`."""
    factors = _factor_values(spec)
    draws = _draws(spec)
    order = param_names(spec)
    out = []
    for combo in itertools.product(*factors.values()):
        for draw in draws:
            point = draw.copy()
            for name, value in zip(factors, combo):
                point.update(value if isinstance(value, dict) else {name: value})
            out.append({name: point[name] for name in order})
    return out


def setup_digest(setup: Setup, seed: int) -> str:
    """The content key of a trial: a hash of its whole setup and seed."""
    return hashlib.sha256(msgspec.json.encode([setup, seed])).hexdigest()[:20]


def expand(spec: SweepSpec) -> list[Trial]:
    """Every trial of the spec, resolved (point-major, seed-minor)."""
    base = _base(spec)
    seeds = trial_seeds(spec)
    trials: list[Trial] = []
    for p, point in enumerate(points(spec)):
        typed = {name: _typed(base, name, v) for name, v in point.items()}
        try:
            setup = _apply(base, typed, f"{spec.origin}: point {p}")
            error = ""
            values = {name: _effective(setup, name) for name in typed}
        except (ConfigError, ValueError) as exc:
            setup, error, values = None, f"{type(exc).__name__}: {exc}", typed
        for seed in seeds:
            if setup is not None:
                key = setup_digest(setup, seed)
            else:
                key = hashlib.sha256(msgspec.json.encode([spec.origin, typed, seed])).hexdigest()[:20]
            trials.append(Trial(len(trials), p, seed, values, key, setup, error))
    return trials


def _effective(setup: Setup, name: str):
    """The value a param has in a resolved setup (as decoded: an int given for a float
    field reads back as a float)."""
    part, path = _split(name)
    return _lookup(msgspec.to_builtins(getattr(setup, part)), path, name)
