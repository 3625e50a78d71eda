"""`rover campaign entrapment` and its report: where each controller fails on harder ground.

The paper's claim (Matsuoka et al.): a kinematic heading controller, by speeding up the
wheels on the outside of its correcting turn, drives them into slip-sinkage and entrapment on
loose soil; deceleration-only control avoids it. The shipped scenarios (configs/scenarios/,
each documented with why it stresses the controllers) put EX1 where the paper's future work
says the difference should show:

- ``cross-slope``: a 15 deg cross slope, the short-grouser side downhill;
- ``soft-patch``: a patch of loose, weak sand under the long-grouser side;
- ``heading-error``: a start 20 deg off the path.

Each scenario gives a straight path (Y = 0) that the controllers follow by line-of-sight
guidance. Open loop, deceleration-only and kinematic run every scenario with the same seeds,
terrain and gains (nothing is tuned per controller), as real services in lockstep, one MCAP
log per trial: one lane of services per job, up across the trials, each trial a RunRequest on
its scenario (services.lab.trials.run_lanes, as the paper campaign runs; tests/test_lanes.py
checks that a lane's trial equals a fresh-process one).

The report (``rover report DIR`` dispatches here for an entrapment campaign) computes per
trial, from its log, and per (scenario, mode) over the trials:

- ``entrapped``: trials in which the rover was stuck (the plant's flag: commanded but moved
  less than ``[entrapment] stuck_distance`` over ``stuck_window``) or a wheel embedded
  (sinkage above the rover file's ``[entrapment] sinkage_max``) before the end (a count);
- the outer wheels: the side on the outside of the correcting turn, the one the kinematic
  baseline speeds up (and deceleration-only leaves at v_ref): per scenario, the side whose
  command exceeds the other's on average over the controlled trials;
- ``sinkage_outer_peak_mm`` (and the mean in the Markdown), ``slip_outer_peak``: the largest
  over the outer wheels after the wheels' spin-up from rest (``STARTUP_S``), mean over trials;
- ``progress_m``: distance along the path at the end; ``y_final_m``: the cross-track error at
  the end (positive left of the path), means over trials;
- ``energy_j``: the motors' positive mechanical work, the sum over wheels of max(0, tau w)
  from the plant's wheel state (motor torque and speed at every control tick), integrated
  over the run; no regeneration, no electrical losses; mean over trials.

DIR/report/entrapment.csv has one row per (scenario, mode) with exactly :data:`COLUMNS`;
DIR/report/entrapment.md the tables, the per-seed comparison and the figures
(``entrapment_sinkage.png``: the sinkage of each side over the distance along the path;
``entrapment_trajectories.png``: the trajectories over the terrain, its slope, its soil
patches and the path; ``entrapment_cross_track.png``: the controlled modes' cross-track
error over the distance along the path). ``rover campaign entrapment --scenario FILE`` runs
any one scenario instead, a curved path such as configs/scenarios/s-curve.toml included.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple, Sequence

import msgspec
import numpy as np

from schemas.messages import ControllerStatus, Truth, WheelCommand, WheelState
from services.config import ConfigError, override
from services.controller.core import load_controller_config
from services.controller.guidance import Path as RefPath
from services.controller.laws import LAWS
from services.controller.node import config_for
from services.lab.analysis import read_messages
from services.tracking import track
from services.plant.params import load_vehicle
from services.plant.scenario import Scenario, load_scenario
from services.plant.terrain import TerrainMap
from services.rover import Rover, load_rover

__all__ = ["SCENARIOS", "MODES", "TRIALS", "COLUMNS", "STARTUP_S", "TrialRun", "TrialMetrics",
           "energy", "wheel_work",
           "load_trial", "reference_path", "outer_side", "trial_metrics", "rows",
           "run_entrapment", "write_report", "main_from_campaign"]

SCENARIOS = ("scenarios/cross-slope.toml", "scenarios/soft-patch.toml",
             "scenarios/heading-error.toml")
MODES = ("open", "decel", "kinematic")
TRIALS = 3
COLUMNS = ("scenario", "mode", "trials", "entrapped", "sinkage_outer_peak_mm", "slip_outer_peak",
           "progress_m", "y_final_m", "energy_j")
# Chosen: the wheels spin up from rest in the first ~0.25 s of every run (slip up to 0.3 in
# every mode, open loop included); the peaks are taken after it.
STARTUP_S = 0.25


class TrialRun:
    """One trial's messages, in stamp order: truths, commands, controller statuses and the
    plant's wheel states."""

    def __init__(self, truths: list[Truth], commands: list[WheelCommand],
                 statuses: list[ControllerStatus], states: list[WheelState]):
        self.truths, self.commands, self.statuses, self.states = truths, commands, statuses, states


def load_trial(log: str | Path) -> TrialRun:
    """A trial's MCAP log in one pass (one truth per stamp: the plant may send the first one
    twice to a slow subscriber)."""
    buckets = read_messages(log, ("Truth", "WheelCommand", "ControllerStatus", "WheelState"))
    truths = list({t.stamp_ns: t for t in buckets["Truth"]}.values())
    return TrialRun(truths, buckets["WheelCommand"], buckets["ControllerStatus"],
                    buckets["WheelState"])


def reference_path(scenario: Scenario) -> RefPath:
    """The path a scenario's run is measured against: its ``[scenario.path]``, else the
    paper's line Y = 0 along +X."""
    if scenario.path.given:
        return RefPath.from_spec(scenario.path)
    return RefPath(np.array([[0.0, 0.0], [1e4, 0.0]]))


def outer_side(runs: Sequence[tuple[str, TrialRun]]) -> str:
    """The outer side of a scenario's correcting turn: the side commanded faster on average
    over the controlled trials ((mode, run) pairs; open loop commands both sides alike).
    Without a controlled trial, from the drift: a rover that drifted right (Y < 0) would
    correct by turning left, its right side outside ("right")."""
    diff, n = 0.0, 0
    for mode, run in runs:
        if mode == "open":
            continue
        for status in run.statuses:
            diff += status.v_left - status.v_right
            n += 1
    if n and diff != 0.0:
        return "left" if diff > 0 else "right"
    drift = sum(run.truths[-1].pose.y for _, run in runs if run.truths)
    return "right" if drift < 0 else "left"


class TrialMetrics(msgspec.Struct, kw_only=True):
    """One trial's figures (units in the names; sinkage in mm)."""

    scenario: str
    mode: str
    seed: int
    outer: str
    stuck: bool
    embedded: bool
    entrapped: bool
    completed: bool
    sinkage_outer_peak_mm: float
    sinkage_outer_mean_mm: float
    sinkage_inner_peak_mm: float
    slip_outer_peak: float
    progress_m: float
    y_final_m: float
    cross_max_abs_m: float
    energy_j: float
    path_travelled_m: float
    duration_s: float
    cmd_max: float


def energy(states: Sequence[WheelState]) -> float:
    """The motors' positive mechanical work [J]: sum over wheels of max(0, torque * omega),
    held over each control period (rectangle rule on the ticks' stamps)."""
    total = 0.0
    for a, b in zip(states, states[1:]):
        power = sum(max(0.0, tau * w) for tau, w in zip(a.torque, a.omega))
        total += power * (b.stamp_ns - a.stamp_ns) * 1e-9
    return total


def wheel_work(truths: Sequence[Truth]) -> float:
    """The wheels' positive work on the soil [J]: the sum over wheels of max(0, soil torque *
    omega) from the plant's truth, held over each truth period (rectangle rule on the
    stamps); a braked wheel, driven by the soil, counts nothing. Unlike :func:`energy` it
    needs only the truths, so the in-process run and the services' log give it alike."""
    total = 0.0
    for a, b in zip(truths, truths[1:]):
        power = sum(max(0.0, w.torque * w.omega) for w in a.wheels)
        total += power * (b.stamp_ns - a.stamp_ns) * 1e-9
    return total


def trial_metrics(run: TrialRun, scenario: Scenario, mode: str, seed: int, rover: Rover,
                  outer: str, sinkage_max: float, distance_m: float) -> TrialMetrics:
    """The figures of one trial of ``scenario`` (see the module's docstring)."""
    truths = run.truths
    if not truths:
        raise ValueError("no truth messages: the run never started")
    wheels = rover.indices(outer)
    inner = rover.indices("left" if outer == "right" else "right")
    t = np.array([x.stamp_ns for x in truths]) * 1e-9
    sink = np.array([[w.sinkage for w in x.wheels] for x in truths])
    slip = np.array([[w.slip for w in x.wheels] for x in truths])
    after = t >= STARTUP_S
    if not after.any():
        after = np.ones_like(t, dtype=bool)
    xy = np.array([(x.pose.x, x.pose.y) for x in truths])
    travelled = float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0
    along, cross = track(reference_path(scenario), truths)
    stuck = any(x.stuck for x in truths)
    embedded = bool((sink > sinkage_max).any())
    return TrialMetrics(
        scenario=scenario.name, mode=mode, seed=seed, outer=outer, stuck=stuck,
        embedded=embedded, entrapped=stuck or embedded,
        completed=travelled >= distance_m - 1e-9,
        sinkage_outer_peak_mm=float(sink[after][:, wheels].max() * 1e3),
        sinkage_outer_mean_mm=float(sink[after][:, wheels].mean() * 1e3),
        sinkage_inner_peak_mm=float(sink[after][:, inner].max() * 1e3),
        slip_outer_peak=float(slip[after][:, wheels].max()),
        progress_m=float(along[-1]), y_final_m=float(cross[-1]),
        cross_max_abs_m=float(np.abs(cross).max()), energy_j=energy(run.states),
        path_travelled_m=travelled, duration_s=float(t[-1]),
        cmd_max=max((max(c.v) for c in run.commands), default=0.0))


def rows(metrics: Sequence[TrialMetrics]) -> list[dict]:
    """One row per (scenario, mode), in order of appearance: :data:`COLUMNS`, means over the
    trials but ``entrapped`` (a count) and ``trials``."""
    cells: dict[tuple[str, str], list[TrialMetrics]] = {}
    for m in metrics:
        cells.setdefault((m.scenario, m.mode), []).append(m)
    out = []
    for (scenario, mode), cell in cells.items():
        mean = lambda field: float(np.mean([getattr(m, field) for m in cell]))  # noqa: E731
        out.append({"scenario": scenario, "mode": mode, "trials": len(cell),
                    "entrapped": sum(m.entrapped for m in cell),
                    "sinkage_outer_peak_mm": mean("sinkage_outer_peak_mm"),
                    "slip_outer_peak": mean("slip_outer_peak"),
                    "progress_m": mean("progress_m"), "y_final_m": mean("y_final_m"),
                    "energy_j": mean("energy_j")})
    return out


# ----------------------------------------------------------------------------- the campaign

class EntrapmentTrial(msgspec.Struct, kw_only=True):
    """One run of the entrapment campaign (the paper campaign's Trial plus its scenario)."""

    scenario: str  # the scenario file
    name: str  # the scenario's name
    rover_id: str
    mode: str
    v_ref: float
    trial: int
    seed: int
    log: str
    wall_s: float = 0.0
    ok: bool = False
    error: str = ""


def plan(scenarios: Sequence[str], modes: Sequence[str], n_trials: int, base_seed: int,
         v_ref: float) -> list[EntrapmentTrial]:
    """The trials: trial k of every (scenario, mode) shares seed base + k."""
    out = []
    for file in scenarios:
        name = load_scenario(file).name
        for mode in modes:
            for k in range(n_trials):
                rover_id = f"{name}-{mode}-t{k}"
                out.append(EntrapmentTrial(scenario=file, name=name, rover_id=rover_id,
                                           mode=mode, v_ref=v_ref, trial=k, seed=base_seed + k,
                                           log=f"logs/{rover_id}.mcap"))
    return out


def run_entrapment(out: Path, scenarios: Sequence[str] = SCENARIOS,
                   modes: Sequence[str] = MODES, n_trials: int = TRIALS,
                   jobs: int | None = None, base_seed: int = 0,
                   distance_m: float | None = None, rover: str | None = None,
                   progress: bool = True, force: bool = False) -> list[EntrapmentTrial]:
    """Run every trial (``jobs`` at a time) through the services and write
    ``out/campaign.json``. Bad input is a ConfigError before any directory or process."""
    from services.lab.trials import Trial as CampaignTrial, free_endpoint, rover_name, run_lanes
    from services.up import Stack

    out = Path(out)
    for bad, message in ((n_trials < 1, f"--trials {n_trials}: at least 1 trial per scenario and mode"),
                         (jobs is not None and jobs < 1, f"--jobs {jobs}: at least 1 trial at once"),
                         (base_seed < 0, f"--seed {base_seed}: seeds are >= 0")):
        if bad:  # named by the one option that is wrong
            raise ConfigError(message)
    if (out / "campaign.json").exists() and not force:
        raise ConfigError(f"--out {out} holds a campaign already: give a new --out (or --force)")
    v_ref = load_controller_config().v_ref
    rovers = {}
    for file in scenarios:
        setup = load_scenario(file)  # a bad scenario file fails here (its file and field)
        if distance_m is not None:
            override(setup, origin="--distance", distance_m=distance_m)
        rovers[file] = rover_name(setup.rover if rover is None else rover)
        load_rover(rovers[file])
        for mode in modes:
            config_for(mode, v_ref, rover=rovers[file])
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    todo = plan(scenarios, modes, n_trials, base_seed, v_ref)
    jobs = jobs or os.cpu_count() or 1
    router = Stack({"router": ["router", "--listen", free_endpoint()]}, out)
    endpoint = router.commands["router"][-1]
    cancel = threading.Event()
    start = time.monotonic()
    done: list[EntrapmentTrial] = []

    by_id = {t.rover_id: t for t in todo}
    lock = threading.Lock()

    def finished(ran: CampaignTrial) -> None:  # a lane's thread
        trial = by_id[ran.rover_id]
        trial.wall_s, trial.ok, trial.error = ran.wall_s, ran.ok, ran.error
        with lock:
            done.append(trial)
            if progress:
                sys.stderr.write(f"\r{len(done)}/{len(todo)} trials, {time.monotonic() - start:5.1f} s "
                                 f"({trial.rover_id} {'ok' if trial.ok else 'FAILED'})   ")
                sys.stderr.flush()

    # a lane's services run one rover: one round of lanes per rover file, each trial on its scenario
    by_rover: dict[str, list[CampaignTrial]] = {}
    for t in todo:
        by_rover.setdefault(rovers[t.scenario], []).append(CampaignTrial(
            rover_id=t.rover_id, mode=t.mode, v_ref=t.v_ref, trial=t.trial, seed=t.seed, log=t.log))
    router.start("router")
    try:
        router.wait_port("router", "127.0.0.1", int(endpoint.rsplit(":", 1)[1]))
        for rover_file, group in by_rover.items():
            run_lanes(group, jobs, endpoint, lambda t: by_id[t.rover_id].scenario, out, rover_file,
                      distance_m, cancel, finished)
    finally:
        router.stop()
        if progress:
            sys.stderr.write("\n")
    order = {t.rover_id: i for i, t in enumerate(todo)}
    done.sort(key=lambda t: order[t.rover_id])
    manifest = {"campaign": "entrapment", "scenarios": list(scenarios),
                "rovers": rovers, "distance_m": distance_m, "modes": list(modes),
                "trials_per_cell": n_trials, "jobs": jobs, "v_ref": v_ref,
                "wall_s": time.monotonic() - start, "trials": msgspec.to_builtins(done)}
    (out / "campaign.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return done


def main_from_campaign(args: argparse.Namespace) -> int:
    """`rover campaign entrapment ...` (services.lab.campaign's parser): --out, --modes,
    --trials, --jobs, --seed, --distance, --rover, --report; ``--scenario FILE`` other than
    the paper's default runs that one scenario instead of the shipped three."""
    from services.plant.scenario import DEFAULT_SCENARIO

    scenarios = SCENARIOS if args.scenario == DEFAULT_SCENARIO else (args.scenario,)
    modes = args.modes if args.modes else MODES
    done = run_entrapment(args.out, scenarios, modes, args.trials, args.jobs, args.seed,
                          args.distance, args.rover, force=getattr(args, "force", False))
    failed = [t for t in done if not t.ok]
    wall = json.loads((args.out / "campaign.json").read_text())["wall_s"]
    print(f"campaign entrapment: {len(done) - len(failed)}/{len(done)} trials in {wall:.1f} s "
          f"-> {args.out}")
    for t in failed:
        print(f"  {t.rover_id} failed: {t.error}", file=sys.stderr)
    if args.report and not failed:
        from services.lab.markdown import report_dir, written

        write_report(args.out)
        print(written(report_dir(args.out)))
    return 1 if failed else 0


# ------------------------------------------------------------------------------- the report

class _Loaded(NamedTuple):
    trial: dict  # its manifest entry
    scenario: Scenario
    run: TrialRun


def _load(directory: Path, manifest: dict) -> tuple[list[_Loaded], list[dict]]:
    loaded, failed = [], []
    scenarios: dict[str, Scenario] = {}
    for trial in manifest["trials"]:
        if not trial["ok"]:
            failed.append(trial)
            continue
        file = trial["scenario"]
        if file not in scenarios:
            scenarios[file] = load_scenario(file)
            if manifest.get("distance_m") is not None:
                scenarios[file] = override(scenarios[file], distance_m=manifest["distance_m"])
        loaded.append(_Loaded(trial, scenarios[file], load_trial(directory / trial["log"])))
    return loaded, failed


def write_report(directory: str | Path, rover: str | Path | None = None,
                 out: str | Path | None = None) -> str:
    """Write entrapment.csv, entrapment.md and the figures of an entrapment campaign into
    ``out`` (default DIR/report); ``rover`` overrides the scenarios' rover files. Returns the
    Markdown."""
    directory = Path(directory)
    manifest = json.loads((directory / "campaign.json").read_text())
    if manifest.get("campaign") != "entrapment":
        raise ConfigError(f"{directory}: not an entrapment campaign")
    out = directory / "report" if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    loaded, failed = _load(directory, manifest)
    if not loaded:
        raise SystemExit(f"{directory}: no successful trial to report on")
    for trial in failed:
        print(f"report: excluded failed trial {trial['rover_id']}: {trial['error']}",
              file=sys.stderr)
    metrics: list[TrialMetrics] = []
    outers: dict[str, str] = {}
    by_scenario: dict[str, list[_Loaded]] = {}
    for item in loaded:
        by_scenario.setdefault(item.scenario.name, []).append(item)
    for name, items in by_scenario.items():
        scenario = items[0].scenario
        rover_file = rover or manifest["rovers"][items[0].trial["scenario"]]
        the_rover = load_rover(rover_file)
        limit = load_vehicle(rover_file).entrapment.sinkage_max
        outers[name] = outer_side([(i.trial["mode"], i.run) for i in items])
        for i in items:
            metrics.append(trial_metrics(i.run, scenario, i.trial["mode"], i.trial["seed"],
                                         the_rover, outers[name], limit, scenario.distance_m))
    table = rows(metrics)
    with (out / "entrapment.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(table)
    files = _figures(by_scenario, outers, out)
    text = _markdown(manifest, table, metrics, outers, files, failed, by_scenario)
    (out / "entrapment.md").write_text(text)
    return text


def _label(mode: str) -> str:
    return LAWS[mode].label if mode in LAWS else mode


def _markdown(manifest: dict, table: list[dict], metrics: list[TrialMetrics],
              outers: dict[str, str], files: list[str], failed: list[dict],
              by_scenario: dict) -> str:
    lines = ["# Entrapment campaign", "",
             f"{len(metrics)} trials ({manifest['trials_per_cell']} per scenario and controller, "
             f"seeds {manifest['trials'][0]['seed']}..), v_ref {manifest['v_ref']:g} m/s, through "
             "the services in lockstep; the same terrain, seeds and gains for every controller. "
             "Entrapped: stuck (no progress while commanded) or a wheel sunk past the rover's "
             "`[entrapment] sinkage_max`. Outer wheels: the side the kinematic baseline speeds "
             "up in its correcting turn. Peaks after the first "
             f"{STARTUP_S:g} s (the spin-up from rest); means over the trials; y_final is the "
             "cross-track error against the path (> 0 left).", ""]
    for name in by_scenario:
        lines += [f"## {name} (outer wheels: {outers[name]})", "",
                  "| controller | trials | entrapped | outer sinkage peak / mean [mm] | "
                  "inner sinkage peak [mm] | outer slip peak | progress [m] | "
                  "final cross-track [m] | largest \\|e\\| [m] | energy [J] (J/m) | "
                  "largest command [m/s] |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for row in (r for r in table if r["scenario"] == name):
            cell = [m for m in metrics if m.scenario == name and m.mode == row["mode"]]
            mean = lambda f: float(np.mean([getattr(m, f) for m in cell]))  # noqa: E731
            per_m = mean("energy_j") / max(mean("path_travelled_m"), 1e-9)
            lines.append(
                f"| {_label(row['mode'])} | {row['trials']} | {row['entrapped']} | "
                f"{row['sinkage_outer_peak_mm']:.1f} / {mean('sinkage_outer_mean_mm'):.1f} | "
                f"{mean('sinkage_inner_peak_mm'):.1f} | "
                f"{row['slip_outer_peak']:.2f} | {row['progress_m']:.2f} | "
                f"{row['y_final_m']:+.3f} | {mean('cross_max_abs_m'):.3f} | "
                f"{row['energy_j']:.0f} ({per_m:.1f}) | {max(m.cmd_max for m in cell):.3f} |")
        kin = {m.seed: m for m in metrics if m.scenario == name and m.mode == "kinematic"}
        dec = {m.seed: m for m in metrics if m.scenario == name and m.mode == "decel"}
        seeds = sorted(set(kin) & set(dec))
        if seeds:
            ratios = [kin[s].sinkage_outer_peak_mm / dec[s].sinkage_outer_peak_mm for s in seeds]
            deeper = sum(r >= 1.5 for r in ratios)
            lines += ["", "Per seed, outer sinkage peak kinematic / deceleration-only: "
                      + ", ".join(f"seed {s} {kin[s].sinkage_outer_peak_mm:.1f} / "
                                  f"{dec[s].sinkage_outer_peak_mm:.1f} mm = {r:.2f}"
                                  for s, r in zip(seeds, ratios)) + ".",
                      f"Kinematic entrapped in {sum(kin[s].entrapped for s in seeds)} of "
                      f"{len(seeds)} seeds, deceleration-only in "
                      f"{sum(dec[s].entrapped for s in seeds)}; deceleration-only completed "
                      f"the path in {sum(dec[s].completed for s in seeds)} of {len(seeds)}; "
                      f"the kinematic outer wheels sank at least 50 % deeper in {deeper} of "
                      f"{len(seeds)}."]
        lines.append("")
    if failed:
        lines += ["## Failed trials (left out)", ""] + [
            f"- {t['rover_id']}: {t['error'].splitlines()[0] if t['error'] else 'failed'}"
            for t in failed] + [""]
    lines += [f"![{f}]({f})" for f in files] + [""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the figures

# Coinciding lines: deceleration-only wide beneath, the others narrower on top, so that both
# show (services.lab.figures owns each mode's colour and dashes).
UNDER = {"decel": dict(lw=2.8, zorder=2)}
OVER = dict(lw=1.3, zorder=3)


def _line(mode: str, bold: bool) -> dict:
    """Colour, width and z-order of a mode's line (a later seed: thin and faint)."""
    from services.lab.figures import MODE_STYLES, OTHER_STYLE

    style = dict(color=MODE_STYLES.get(mode, OTHER_STYLE)["color"], **UNDER.get(mode, OVER))
    return style if bold else dict(style, lw=0.5, alpha=0.45)


def _legend_beside(ax, **kwargs) -> None:
    """The legend right of the axes, off the data (the layout makes room for it)."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def _figures(by_scenario: dict, outers: dict[str, str], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(by_scenario)
    files = []
    # sinkage of the outer wheels over the distance along the path
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 2.8 * len(names)), squeeze=False,
                             layout="constrained")
    for ax, name in zip(axes[:, 0], names):
        items = by_scenario[name]
        scenario = items[0].scenario
        path = reference_path(scenario)
        first: dict[str, bool] = {}
        for item in sorted(items, key=lambda i: i.trial["seed"]):
            mode, run = item.trial["mode"], item.run
            rover = load_rover(scenario.rover)
            along, _ = track(path, run.truths)
            bold = mode not in first
            first[mode] = True
            for side, dash in ((outers[name], "-"), (_other(outers[name]), (0, (2, 2)))):
                wheels = rover.indices(side)
                z = np.array([[x.wheels[i].sinkage for i in wheels] for x in run.truths]).mean(1)
                outer = side == outers[name]
                style = _line(mode, bold)
                if bold and not outer:
                    style.update(lw=style["lw"] * 0.6, alpha=0.75)
                ax.plot(along, z * 1e3, ls=dash, **style,
                        label=f"{_label(mode)}, {side} ({'outer' if outer else 'inner'})"
                        if bold else None)
        for p in scenario.terrain.patch:  # where the soil is another one (its X range)
            ax.axvspan(p.x_min, p.x_max, color="#c8a165", alpha=0.15, lw=0)
            ax.text(p.x_min, 2, f" {Path(p.soil).stem} at Y {p.y_min:g}..{p.y_max:g} m",
                    fontsize=7, va="bottom")
        limit = load_vehicle(scenario.rover).entrapment.sinkage_max
        ax.axhline(limit * 1e3, color="k", lw=0.8, ls=":")
        ax.text(0.0, limit * 1e3, " entrapment limit", va="bottom", fontsize=8)
        ax.set_title(f"{name}: sinkage per side (mean of its wheels), outer solid, inner "
                     "dashed; first seed bold", fontsize=10)
        ax.set_xlabel("distance along the path [m]")
        ax.set_ylabel("sinkage [mm]")
        _legend_beside(ax, fontsize=7)
        ax.set_ylim(0, limit * 1e3 * 1.25)
        ax.grid(alpha=0.3)
    fig.savefig(out / "entrapment_sinkage.png", dpi=110)
    plt.close(fig)
    files.append("entrapment_sinkage.png")
    # trajectories over the terrain
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 3.2 * len(names)), squeeze=False,
                             layout="constrained")
    for ax, name in zip(axes[:, 0], names):
        items = by_scenario[name]
        scenario = items[0].scenario
        xs = np.concatenate([[x.pose.x for x in i.run.truths] for i in items])
        ys = np.concatenate([[x.pose.y for x in i.run.truths] for i in items])
        path = reference_path(scenario)
        x0, x1 = min(xs.min(), 0.0) - 0.5, max(xs.max(), 1.0) + 0.5
        y0, y1 = min(ys.min(), -0.5) - 0.5, max(ys.max(), 0.5) + 0.5
        terrain = _terrain_map(scenario)
        if terrain is not None and terrain.sloped:
            gx, gy = np.meshgrid(np.linspace(x0, x1, 60), np.linspace(y0, y1, 40))
            h = terrain.height(gx, gy)
            cs = ax.contourf(gx, gy, h, levels=12, cmap="Greys", alpha=0.35)
            fig.colorbar(cs, ax=ax, label="height [m]", fraction=0.04)
        for p in scenario.terrain.patch:
            ax.add_patch(matplotlib.patches.Rectangle(
                (p.x_min, p.y_min), p.x_max - p.x_min, p.y_max - p.y_min, color="#c8a165",
                alpha=0.35, lw=0, label=f"soil patch: {Path(p.soil).stem}"))
        v = path.vertices
        ax.plot(v[:, 0], v[:, 1], color="k", lw=1.0, ls="--", label="path")
        first = {}
        for item in sorted(items, key=lambda i: i.trial["seed"]):
            mode = item.trial["mode"]
            bold = mode not in first
            first[mode] = True
            ax.plot([x.pose.x for x in item.run.truths], [x.pose.y for x in item.run.truths],
                    **_line(mode, bold), label=_label(mode) if bold else None)
        slope = scenario.terrain
        to_scale = (y1 - y0) > 0.3 * (x1 - x0)  # a curve: draw it to scale
        ax.set_title(f"{name}: slopes {slope.slope_along_deg:g} deg along X, "
                     f"{slope.slope_across_deg:g} deg across (rising to +Y)"
                     + ("" if to_scale else "; axes not to scale"), fontsize=10)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        if to_scale:
            ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("X [m]")
        ax.set_ylabel("Y [m]")
        _legend_beside(ax, fontsize=7)
        ax.grid(alpha=0.3)
    fig.savefig(out / "entrapment_trajectories.png", dpi=110)
    plt.close(fig)
    files.append("entrapment_trajectories.png")
    # the cross-track error against the path over the distance along it (the controlled modes)
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 2.6 * len(names)), squeeze=False,
                             layout="constrained")
    for ax, name in zip(axes[:, 0], names):
        items = by_scenario[name]
        path = reference_path(items[0].scenario)
        first = {}
        for item in sorted(items, key=lambda i: i.trial["seed"]):
            mode = item.trial["mode"]
            if mode == "open":
                continue  # metres off: it would flatten the others
            along, cross = track(path, item.run.truths)
            bold = mode not in first
            first[mode] = True
            ax.plot(along, cross * 100, **_line(mode, bold), label=_label(mode) if bold else None)
        ax.axhline(0.0, color="k", lw=0.8, ls="--")
        ax.set_title(f"{name}: cross-track error against the path (> 0 left; open loop not "
                     "drawn); first seed bold", fontsize=10)
        ax.set_xlabel("distance along the path [m]")
        ax.set_ylabel("cross-track error [cm]")
        _legend_beside(ax, fontsize=8)
        ax.grid(alpha=0.3)
    fig.savefig(out / "entrapment_cross_track.png", dpi=110)
    plt.close(fig)
    files.append("entrapment_cross_track.png")
    return files


def _other(side: str) -> str:
    return "left" if side == "right" else "right"


def _terrain_map(scenario: Scenario) -> TerrainMap | None:
    """The height map of a scenario for drawing (patch soils are not needed for it)."""
    if scenario.terrain.flat:
        return None
    import msgspec.structs as structs

    from services.plant.terramechanics import load_soil

    return TerrainMap.build(structs.replace(scenario.terrain, patch=[]),
                            load_soil(scenario.soil))
