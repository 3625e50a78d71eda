"""`rover campaign laws`: every controller law on every laws scenario, on the sweep engine.

The paper's question (Matsuoka et al.): is deceleration-only control safer than speeding the
outer wheels up? Its future work: curved paths, slopes, uneven soil, dynamic velocity
baselines, a hybrid of anchoring and torque vectoring; its state of the art: EKF slip
estimators. This campaign runs every law of services.controller.laws.LAWS (decel,
kinematic, open, hybrid, dynamic-vref, slip-ekf) on each scenario of :data:`SCENARIOS`
with both bracketing slip-sinkage sets of the terramechanics (the ``soil_set`` low and high:
configs/soil/sagamihara_silica_sand_low.toml, _high.toml; a scenario's soft patches take
their soil's file of the same set, e.g. loose_sand_robomech2020_high.toml, as ``together``
paths of the soil param: one slip-sinkage law on every soil) and the same trial seeds, with
the same gains and parameters everywhere (nothing is tuned per scenario or per law).

It runs on the sweep engine (services.lab.sweep): the base spec configs/sweeps/laws.toml is
made one spec per scenario (its ``scenario``, ``name`` and distance replaced), each run by
:func:`services.lab.sweep.run_sweep` into ``DIR/sweeps/<scenario>/`` on one shared Dask
engine (a LocalCluster of ``--jobs`` workers, or ``--scheduler``), and written there as
``spec.toml`` so that `rover sweep` can re-run, resume or spread any one of them. A re-run of
the campaign resumes (the sweep's resume); ``--force`` deletes what it wrote first.

The report (``--report``, or :func:`write_report`): ``DIR/report/laws.csv`` with exactly
:data:`COLUMNS`, one row per (law, scenario, soil set); ``DIR/report/laws.md`` with the table
and ``DIR/report/laws_<scenario>.png``, one figure per scenario. Per trial (the sweep's row):

- entrapped (:func:`entrapped`, one definition for every law): the plant's flags with the
  rover file's ``[entrapment]`` thresholds: stuck (commanded, it moved less than
  ``stuck_distance`` over ``stuck_window``: no progress) or a wheel entrapped (sinkage above
  ``sinkage_max`` or slip above ``slip_max``) during the active traversal;
- outer side: the side of the correcting turn the kinematic baseline speeds up, per scenario
  the side commanded faster on average over the controlled trials (the sign of the rows'
  ``cmd_diff_mean``; services.lab.entrapment.outer_side's rule);
- ``sinkage_outer_peak_mm``, ``slip_outer_peak``, ``slip_inner_peak``: the largest sinkage
  and slip of the outer (inner) wheels over the active traversal (the sweep's
  ``<side>_sinkage_max``, ``<side>_slip_max``); ``progress_m`` along the scenario's path at
  the end; ``cross_track_max_m`` the largest |cross-track error|; ``cmd_max`` the largest
  wheel command; ``energy_j`` the wheels' positive work on the soil
  (services.lab.entrapment.wheel_work); ``time_s`` the run's duration.

The cells are means over the trials, but ``trials`` and ``entrapped`` (counts) and
``cmd_max`` (the largest).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path
from typing import NamedTuple, Sequence

import msgspec
import numpy as np

from services.config import ConfigError, config_path, load_config
from services.controller.laws import LAWS
from services.lab.sweep_spec import SweepFile, SweepSpec, spec_from_dict

__all__ = ["LawsScenario", "SCENARIOS", "BASE_SPEC", "SOIL_PARAM", "COLUMNS", "specs",
           "soil_set", "entrapped", "run_laws", "outer_sides", "rows", "matrix", "write_report",
           "main_from_campaign"]


class LawsScenario(NamedTuple):
    """A scenario of the campaign: its file and the distance it is run over [m] (ours: as
    short as the scenario allows, the machine is shared)."""

    file: str
    distance_m: float


SCENARIOS: tuple[LawsScenario, ...] = (
    LawsScenario("scenarios/soft-patch-outer.toml", 6.0),  # patch x 2-7 m under the outer side
    LawsScenario("scenarios/soft-patch.toml", 6.0),  # ... under the inner side
    LawsScenario("scenarios/heading-error.toml", 6.0),  # 20 deg start, the field sand
    LawsScenario("scenarios/heading-error-soft.toml", 6.0),  # 20 deg start, on the soft sand
    LawsScenario("scenarios/cross-slope-10.toml", 6.0),
    LawsScenario("scenarios/cross-slope-20.toml", 6.0),
    LawsScenario("scenarios/uphill.toml", 6.0),
    LawsScenario("scenarios/s-curve.toml", 10.0),  # into the second arc (15.7 m in all)
)
BASE_SPEC = "sweeps/laws.toml"
SOIL_PARAM = "scenario.soil"  # the param that selects the slip-sinkage set
DISTANCE_PARAM = "scenario.distance_m"
MODE_PARAM = "controller.mode"
COLUMNS = ("law", "scenario", "soil_set", "trials", "entrapped", "progress_m",
           "cross_track_max_m", "sinkage_outer_peak_mm", "slip_outer_peak", "slip_inner_peak",
           "cmd_max", "energy_j", "time_s")
OWNED = ("campaign.json", "sweeps", "report")  # what the campaign writes in --out


def soil_set(soil_file: str) -> str:
    """The set a soil file stands for: the last ``_`` part of its name
    (``soil/sagamihara_silica_sand_high.toml`` -> ``high``)."""
    return Path(soil_file).stem.rsplit("_", 1)[-1]


def entrapped(row: dict) -> bool:
    """The one definition of entrapment for every law: stuck, or a wheel entrapped (sinkage
    or slip beyond the rover file's ``[entrapment]``) during the active traversal."""
    return bool(row["stuck"] or row["left_entrapped"] or row["right_entrapped"])


def specs(scenarios: Sequence[LawsScenario] = SCENARIOS, modes: Sequence[str] | None = None,
          trials: int | None = None, first_seed: int | None = None,
          distance_m: float | None = None, base: str = BASE_SPEC) -> list[SweepSpec]:
    """The campaign's sweep specs, one per scenario: the base spec with its scenario, name
    and distance (``distance_m`` overrides every scenario's), and optionally other laws,
    trial count and first seed. A bad value is a ConfigError naming the base spec."""
    file = config_path(base)
    data = msgspec.to_builtins(load_config(file, SweepFile))
    out = []
    for item in scenarios:
        spec = json.loads(json.dumps(data))
        sweep = spec["sweep"]
        sweep["scenario"] = item.file
        sweep["name"] = f"laws-{Path(item.file).stem}"
        if trials is not None or first_seed is not None:
            sweep.pop("seeds", None)
            sweep["replicates"] = trials if trials is not None else sweep.get("replicates", 3)
            sweep["first_seed"] = first_seed if first_seed is not None else sweep.get("first_seed", 0)
        for param in spec["param"]:
            if param["name"] == SOIL_PARAM:
                param["together"] = _patch_sets(item.file, param["values"], file) or None
            if param["name"] == DISTANCE_PARAM:
                param["values"] = [distance_m if distance_m is not None else item.distance_m]
            elif param["name"] == MODE_PARAM and modes:
                param["values"] = list(modes)
        out.append(spec_from_dict(spec, f"{file} for {item.file}"))
    return out


def _patch_sets(scenario_file: str, soil_files: Sequence[str], origin: Path) -> dict[str, list[str]]:
    """The soil patches of a scenario in the slip-sinkage set of each base soil file: patch
    ``i``'s soil ``X.toml`` is ``X_<set>.toml`` (:func:`soil_set`), as a ``together`` path
    of the soil param, so a set is one slip-sinkage law on every soil the rover meets. A set
    file missing for a patch soil is a ConfigError naming it."""
    from services.plant.scenario import load_scenario

    out = {}
    for i, patch in enumerate(load_scenario(scenario_file).terrain.patch):
        stem = Path(patch.soil)
        files = [str(stem.with_name(f"{stem.stem}_{soil_set(f)}{stem.suffix}")) for f in soil_files]
        for f in files:
            try:
                config_path(f)
            except ConfigError:
                raise ConfigError(f"{origin} for {scenario_file}: patch {i}'s soil {patch.soil} "
                                  f"has no slip-sinkage set file {f}") from None
        out[f"scenario.terrain.patch.{i}.soil"] = files
    return out


def _write_spec(spec: SweepSpec, path: Path) -> None:
    import tomli_w

    data = spec.to_dict()
    data["sweep"] = {k: v for k, v in data["sweep"].items() if v is not None}  # TOML has no None
    data["param"] = [{k: v for k, v in p.items() if v is not None} for p in data["param"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"# written by `rover campaign laws` from configs/{BASE_SPEC}: re-run with\n"
                    f"#   rover sweep {path} --out {path.parent}\n" + tomli_w.dumps(data))


def run_laws(out: Path, scenarios: Sequence[LawsScenario] = SCENARIOS,
             modes: Sequence[str] | None = None, trials: int | None = None,
             first_seed: int | None = None, distance_m: float | None = None,
             workers: int | None = None, scheduler: str | None = None, check: int = 0,
             quiet: bool = False, force: bool = False, engine=None) -> dict:
    """Run (or resume) every scenario's sweep into ``out/sweeps/<scenario>/`` on one engine
    (``engine``, left running; else one started from ``scheduler`` / ``workers`` and closed)
    and write ``out/campaign.json``; returns the manifest. Every spec is checked before
    anything runs (a ConfigError names the spec, the param and the field)."""
    from contextlib import nullcontext

    from services.lab.sweep import Engine, run_sweep

    out = Path(out)
    all_specs = specs(scenarios, modes, trials, first_seed, distance_m)
    if force:
        for name in OWNED:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    results = {}
    with nullcontext(engine) if engine is not None else Engine(scheduler, workers) as engine:
        for item, spec in zip(scenarios, all_specs):
            name = Path(item.file).stem
            directory = out / "sweeps" / name
            _write_spec(spec, directory / "spec.toml")
            result = run_sweep(spec, directory, engine=engine, quiet=quiet, check=check,
                               command=f"rover campaign laws --out {out}")
            results[name] = {"trials": result.trials, "ok": result.ok, "failed": result.failed,
                             "ran": result.ran, "wall_s": result.wall_s,
                             "check": result.check or None}
    manifest = {"campaign": "laws", "base_spec": BASE_SPEC,
                "scenarios": [list(s) for s in scenarios], "modes": list(modes or []),
                "distance_m": distance_m, "wall_s": time.monotonic() - start,
                "sweeps": results}
    (out / "campaign.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


# ------------------------------------------------------------------------------- the report

def _trial_rows(directory: Path) -> list[dict]:
    """Every ok row of every scenario's sweep in ``directory/sweeps``, with its scenario
    name (the scenario file's stem) and soil set."""
    from services.lab.sweep import read_rows

    out = []
    for sweep in sorted((directory / "sweeps").glob("*/")):
        table = read_rows(sweep)
        if table is None:
            continue
        for row in table.to_pylist():
            if row["ok"]:
                out.append(row | {"scenario": sweep.name, "soil_set": soil_set(row[SOIL_PARAM])})
    return out


def outer_sides(trials: Sequence[dict]) -> dict[str, str]:
    """Per scenario, the side commanded faster on average over the controlled trials (open
    loop commands both alike): the outer side of the correcting turn."""
    diff: dict[str, list[float]] = {}
    for row in trials:
        if row["mode"] != "open":
            diff.setdefault(row["scenario"], []).append(row["cmd_diff_mean"])
    return {name: "left" if np.mean(d) > 0 else "right" for name, d in diff.items()}


def rows(trials: Sequence[dict], outer: dict[str, str]) -> list[dict]:
    """One row per (law, scenario, soil set), in order of law then scenario then set:
    :data:`COLUMNS` (module docstring)."""
    cells: dict[tuple[str, str, str], list[dict]] = {}
    for row in trials:
        cells.setdefault((row["mode"], row["scenario"], row["soil_set"]), []).append(row)
    order = {name: i for i, name in enumerate(LAWS)}
    scen = {Path(s.file).stem: i for i, s in enumerate(SCENARIOS)}
    out = []
    for (law, scenario, soil), cell in sorted(
            cells.items(), key=lambda kv: (order.get(kv[0][0], 99), scen.get(kv[0][1], 99), kv[0][2])):
        side = outer.get(scenario, "right")
        inner = "left" if side == "right" else "right"
        mean = lambda key: float(np.mean([r[key] for r in cell]))  # noqa: E731
        out.append({"law": law, "scenario": scenario, "soil_set": soil, "trials": len(cell),
                    "entrapped": sum(entrapped(r) for r in cell),
                    "progress_m": mean("progress_m"),
                    "cross_track_max_m": mean("cross_track_max_m"),
                    "sinkage_outer_peak_mm": mean(f"{side}_sinkage_max") * 1e3,
                    "slip_outer_peak": mean(f"{side}_slip_max"),
                    "slip_inner_peak": mean(f"{inner}_slip_max"),
                    "cmd_max": max(r["cmd_max"] for r in cell),
                    "energy_j": mean("energy_j"), "time_s": mean("duration_s")})
    return out


def write_report(directory: str | Path) -> str:
    """Write laws.csv, laws.md and one figure per scenario into ``DIR/report``; returns the
    Markdown."""
    directory = Path(directory)
    trials = _trial_rows(directory)
    if not trials:
        raise ConfigError(f"{directory}: no finished trial of a laws campaign (DIR/sweeps/*/)")
    outer = outer_sides(trials)
    table = rows(trials, outer)
    out = directory / "report"
    out.mkdir(parents=True, exist_ok=True)
    with (out / "laws.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in table:
            writer.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
    figures = _figures(table, outer, out)
    text = _markdown(table, outer, figures, len(trials))
    (out / "laws.md").write_text(text)
    return text


def _markdown(table: list[dict], outer: dict[str, str], figures: list[str], n: int) -> str:
    lines = ["# Laws campaign", "",
             f"{n} trials: every law on every scenario with both slip-sinkage sets (low: "
             "Lyasko 2010, high: Ding et al. 2011), the same seeds, gains and parameters "
             "(configs/controller.toml). Entrapped: stuck (no progress while commanded) or a "
             "wheel beyond the rover file's `[entrapment]` sinkage or slip, in the active "
             "traversal. Outer: the side of the correcting turn the kinematic baseline speeds "
             "up. Peaks over the active traversal; means over the trials; cmd_max the largest.",
             "",
             "| law | scenario (outer) | soil set | trials | entrapped | progress [m] | "
             "max \\|e\\| [m] | outer sinkage peak [mm] | outer slip peak | inner slip peak | "
             "cmd max [m/s] | energy [J] | time [s] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in table:
        lines.append(f"| {r['law']} | {r['scenario']} ({outer.get(r['scenario'], '?')}) | "
                     f"{r['soil_set']} | {r['trials']} | {r['entrapped']} | "
                     f"{r['progress_m']:.2f} | {r['cross_track_max_m']:.3f} | "
                     f"{r['sinkage_outer_peak_mm']:.1f} | {r['slip_outer_peak']:.2f} | "
                     f"{r['slip_inner_peak']:.2f} | {r['cmd_max']:.2f} | {r['energy_j']:.0f} | "
                     f"{r['time_s']:.1f} |")
    lines += ["", "## At a glance", "",
              "Entrapped trials (low set / high set) and the outer wheels' sinkage peak [mm] and "
              "slip peak with the high set, per scenario and law:", ""] + matrix(table, outer)
    lines += [""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def matrix(table: list[dict], outer: dict[str, str]) -> list[str]:
    """A Markdown table, a row per scenario and a column per law: entrapped trials of the
    low / high set, the high set's outer sinkage peak [mm] and outer slip peak."""
    laws = list(dict.fromkeys(r["law"] for r in table))
    cell = {(r["law"], r["scenario"], r["soil_set"]): r for r in table}
    lines = ["| scenario (outer) | " + " | ".join(laws) + " |",
             "| --- |" + " --- |" * len(laws)]
    for scenario in dict.fromkeys(r["scenario"] for r in table):
        out = []
        for law in laws:
            low, high = cell.get((law, scenario, "low")), cell.get((law, scenario, "high"))
            count = lambda r: str(r["entrapped"]) if r else "-"  # noqa: E731
            peaks = (f"{high['sinkage_outer_peak_mm']:.0f} mm, s {high['slip_outer_peak']:.2f}"
                     if high else "")
            out.append(f"{count(low)}/{count(high)}: {peaks}")
        lines.append(f"| {scenario} ({outer.get(scenario, '?')}) | " + " | ".join(out) + " |")
    return lines


def _figures(table: list[dict], outer: dict[str, str], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("progress_m", "progress along the path [m]"),
              ("sinkage_outer_peak_mm", "outer sinkage peak [mm]"),
              ("slip_outer_peak", "outer slip peak [-]"), ("slip_inner_peak", "inner slip peak [-]"),
              ("cmd_max", "largest command [m/s]"), ("energy_j", "energy [J]"))
    files = []
    for scenario in dict.fromkeys(r["scenario"] for r in table):
        cell = [r for r in table if r["scenario"] == scenario]
        laws = list(dict.fromkeys(r["law"] for r in cell))
        sets = sorted(dict.fromkeys(r["soil_set"] for r in cell))
        limit = _sinkage_limit(scenario)
        fig, axes = plt.subplots(2, 3, figsize=(12, 6.2))
        width = 0.8 / max(1, len(sets))
        for ax, (key, label) in zip(axes.flat, panels):
            for k, soil in enumerate(sets):
                values = [next((r[key] for r in cell if r["law"] == law and r["soil_set"] == soil),
                               np.nan) for law in laws]
                ax.bar(np.arange(len(laws)) + (k - (len(sets) - 1) / 2) * width, values, width,
                       label=f"slip-sinkage set {soil}")
            for i, law in enumerate(laws):
                mine = [r for r in cell if r["law"] == law]
                trapped = sum(r["entrapped"] for r in mine)
                if trapped and key == "progress_m":
                    ax.text(i, 0.1, f"{trapped} of {sum(r['trials'] for r in mine)} entrapped",
                            rotation=90, fontsize=7, ha="center", va="bottom", color="#b00")
            if key == "sinkage_outer_peak_mm" and limit is not None:
                ax.axhline(limit * 1e3, color="k", lw=0.8, ls=":")
                ax.text(0, limit * 1e3, " entrapment limit", fontsize=7, va="bottom")
            ax.set_xticks(range(len(laws)), laws, rotation=30, fontsize=8)
            ax.set_ylabel(label, fontsize=9)
            ax.grid(alpha=0.3, axis="y")
        axes.flat[0].legend(fontsize=7)
        fig.suptitle(f"{scenario}: every law, both slip-sinkage sets (outer side: "
                     f"{outer.get(scenario, '?')}; means over the trials)", fontsize=10)
        fig.tight_layout()
        name = f"laws_{scenario}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        files.append(name)
    return files


def _sinkage_limit(scenario: str) -> float | None:
    """The ``[entrapment] sinkage_max`` [m] of the rover of configs/scenarios/<scenario>.toml
    (None if there is no such file)."""
    from services.plant.params import load_vehicle
    from services.plant.scenario import load_scenario

    file = f"scenarios/{scenario}.toml"
    if not config_path(file).exists():
        return None
    return load_vehicle(load_scenario(file).rover).entrapment.sinkage_max


# ---------------------------------------------------------------------------------- the CLI

def main_from_campaign(args: argparse.Namespace) -> int:
    """`rover campaign laws ...` (services.lab.campaign's parser): --out, --modes (default
    every law), --trials, --seed, --distance, --jobs (LocalCluster workers), --report,
    --force; ``--scenario FILE`` other than the paper's default runs that one scenario."""
    from services.plant.scenario import DEFAULT_SCENARIO

    scenarios = SCENARIOS if args.scenario == DEFAULT_SCENARIO else (
        LawsScenario(args.scenario, args.distance or 6.0),)
    manifest = run_laws(args.out, scenarios, args.modes, args.trials, args.seed, args.distance,
                        workers=args.jobs, force=getattr(args, "force", False))
    sweeps = manifest["sweeps"].values()
    ok, total = sum(s["ok"] for s in sweeps), sum(s["trials"] for s in sweeps)
    print(f"campaign laws: {ok}/{total} trials ok in {manifest['wall_s']:.1f} s -> {args.out}")
    if args.report:
        print(write_report(args.out))
    return 0 if ok == total else 1
