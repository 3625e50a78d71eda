"""`rover sweep` on Dask distributed (services/lab/sweep.py, sweep_spec.py, sweep_report.py).

- a 12-trial sweep on a LocalCluster of two worker processes equals serial in-process runs
  of the same trials bit for bit (every figure and a digest of every truth and command);
  each soil's wheel table is built at most once per worker;
- an interrupted sweep keeps every finished row and a re-run resumes, skipping them, to the
  same rows; a Ctrl-C of `rover sweep` (SIGINT to its process group) exits 130 and loses
  no finished row;
- failing trials (a combination the configs refuse, an error in the closed loop) are rows
  with their error, and the sweep goes on;
- the cross-check re-runs a trial through the services in lockstep and finds the same
  figures (and a row that differs is caught);
- specs: expansion (grid, lhs, random), errors naming the spec, the param and the field;
- `rover calibrate`'s evaluation on the engine equals the serial one.

One LocalCluster (processes, 2 workers) for the module, closed at the end, and no worker
process left behind. Speed is bench/sweep.py's business, not these tests'.
"""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
import tomli_w

from services.config import CONFIG_DIR, ConfigError, override
from services.lab.closed_loop import simulate_batch
from services.lab.sweep import (METRIC_NAMES, Engine, cross_check, read_rows, run_sweep,
                                trial_metrics)
from services.lab.sweep_spec import expand, load_spec, param_names, points, spec_from_dict
from tests.conftest import terminal_sigint

SCENARIO = "scenarios/paper.toml"


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc), but multiprocessing's resource
    tracker: one per interpreter, started by the first spawn, it ends with the interpreter."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        if b"resource_tracker" in cmdline:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry))
    out, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


@pytest.fixture(scope="module")
def engine():
    before = _descendants(os.getpid())
    eng = Engine(workers=2)
    try:
        eng.wait_for_workers(2)
        assert len(_descendants(os.getpid()) - before) >= 2  # two worker processes
        yield eng
    finally:
        eng.close()
        deadline = time.monotonic() + 20
        while _descendants(os.getpid()) - before and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _descendants(os.getpid()) - before, "the LocalCluster left processes behind"


def write_spec(path: Path, sweep: dict, params: list[dict]) -> Path:
    data = {"sweep": {"scenario": SCENARIO, "method": "grid"} | sweep, "param": params}
    path.write_text(tomli_w.dumps(data))
    return path


TWELVE = [  # 2 modes x 2 soils x 3 seeds, 2 m each (past the 1 m start of the active traversal,
    # and far enough for the heading error to leave the deadband: the two laws then differ)
    {"name": "controller.mode", "values": ["decel", "kinematic"]},
    {"name": "soil.friction_angle_deg", "values": [36.0, 39.0]},
    {"name": "scenario.distance_m", "values": [2.0]},
]


@pytest.fixture(scope="module")
def twelve(tmp_path_factory):
    return write_spec(tmp_path_factory.mktemp("spec") / "twelve.toml",
                      {"name": "twelve", "seeds": [0, 1, 2], "batch_size": 4}, TWELVE)


@pytest.fixture(scope="module")
def full(engine, twelve, tmp_path_factory):
    """The twelve-trial sweep, run once on the cluster."""
    out = tmp_path_factory.mktemp("full")
    result = run_sweep(twelve, out, engine=engine, quiet=True)
    return out, result


def rows_by_trial(out: Path) -> dict[int, dict]:
    return {r["trial"]: r for r in read_rows(out).to_pylist()}


def test_a_sweep_on_the_cluster_equals_serial_in_process_runs_bit_for_bit(full, twelve):
    out, result = full
    assert (result.trials, result.ok, result.failed, result.ran) == (12, 12, 0, 12)
    rows = rows_by_trial(out)
    trials = expand(load_spec(twelve))
    assert sorted(rows) == [t.index for t in trials]
    for t in trials:  # each trial alone, a batch of one, in this process (its table from disk)
        s = t.setup
        run = simulate_batch(s.scenario, [t.spec], s.controller, s.sensors,
                             inputs=(s.params, s.soil))[0]
        serial = trial_metrics(run, s)
        row = rows[t.index]
        assert {k: row[k] for k in METRIC_NAMES} == serial, t.index
        assert row["ok"] and row["error"] == "" and row["seed"] == t.seed
        assert (row["mode"], row["controller.mode"]) == (t.values["controller.mode"],) * 2
        assert row["soil.friction_angle_deg"] == t.values["soil.friction_angle_deg"]
    assert len({r["digest"] for r in rows.values()}) == 12  # twelve different runs
    assert {r["worker"] for r in rows.values()} and all(r["wall_s"] > 0 for r in rows.values())
    # each soil's table at most once per worker (two soils here)
    built = {(r["worker"], r["batch"]) for r in rows.values() if r["table_built"]}
    per_worker = {w: sum(1 for x, _ in built if x == w) for w, _ in built}
    assert all(n <= 2 for n in per_worker.values()), per_worker
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["rows"] == 12
    assert manifest["params"] == [p["name"] for p in TWELVE]
    assert manifest["spec"] == load_spec(twelve).to_dict()
    assert {"commit", "versions"} <= set(manifest) and manifest["versions"]["distributed"]
    assert not (out / "parts").exists()  # merged


def test_an_interrupted_sweep_keeps_its_rows_and_resumes_to_the_same_rows(engine, full, twelve,
                                                                          tmp_path):
    def stop_after_the_first_batch(n, result):
        if n == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(twelve, tmp_path, engine=engine, quiet=True, on_batch=stop_after_the_first_batch)
    kept = rows_by_trial(tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and 1 <= len(kept) < 12
    assert (tmp_path / "trials.parquet").exists()
    resumed = run_sweep(twelve, tmp_path, engine=engine, quiet=True)
    assert resumed.ran == 12 - len(kept) and resumed.ok == 12
    assert run_sweep(twelve, tmp_path, engine=engine, quiet=True).ran == 0  # nothing left
    reference = rows_by_trial(full[0])
    final = rows_by_trial(tmp_path)
    for i, row in final.items():
        assert {k: row[k] for k in METRIC_NAMES} == {k: reference[i][k] for k in METRIC_NAMES}
    for i, row in kept.items():  # the rows kept are not run again
        assert final[i]["batch"] == row["batch"] and final[i]["worker"] == row["worker"]


def test_ctrl_c_exits_130_and_loses_no_finished_row(engine, tmp_path):
    spec = write_spec(tmp_path / "long.toml", {"name": "long", "replicates": 30, "batch_size": 2},
                      [{"name": "scenario.distance_m", "values": [3.0]}])
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "sweep", str(spec), "--out", str(out),
                             "--scheduler", engine.address, "--check", "0", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True, preexec_fn=terminal_sigint)
    try:
        deadline = time.monotonic() + 120
        while not glob.glob(str(out / "parts" / "part-*.parquet")):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole group
        assert proc.wait(60) == 130, proc.stdout.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    said = proc.stdout.read().decode()
    kept = rows_by_trial(out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["rows"] == len(kept) >= 2
    assert f"sweep: interrupted, {len(kept)} of 30 done" in said, said  # on the terminal too
    assert all(r["ok"] for r in kept.values())
    # a given scheduler is not ours to stop: it still works, and the sweep resumes on it
    resumed = run_sweep(spec, out, engine=engine, quiet=True)
    assert resumed.ran == 30 - len(kept) and resumed.ok == 30


def test_failing_trials_are_rows_with_their_error_and_the_sweep_goes_on(engine, tmp_path):
    spec = write_spec(tmp_path / "failing.toml", {"name": "failing", "seeds": [0, 1]}, [
        {"name": "controller.rate_hz", "values": [50.0, 30.0]},  # 200 Hz truth: 30 Hz is refused
        {"name": "controller.v_min", "values": [0.2, 0.6]},      # v_min above v_ref 0.5: refused
        {"name": "scenario.distance_m", "values": [0.5]},
    ])
    result = run_sweep(spec, tmp_path, engine=engine, quiet=True)
    assert (result.trials, result.ok, result.failed) == (8, 2, 6)
    rows = rows_by_trial(tmp_path)
    for row in rows.values():
        rate, v_min = row["controller.rate_hz"], row["controller.v_min"]
        if v_min == 0.6:  # refused when the trials were resolved: never run
            assert not row["ok"] and "v_ref 0.5 below v_min 0.6" in row["error"]
            assert row["worker"] is None
        elif rate == 30.0:  # failed on the worker (the batch, then each trial alone)
            assert not row["ok"] and "whole multiple" in row["error"] and row["worker"]
            assert row["y_final"] is None
        else:
            assert row["ok"] and row["error"] == "" and row["y_final"] is not None
    assert run_sweep(spec, tmp_path, engine=engine, quiet=True).ran == 0  # failures are rows too
    assert run_sweep(spec, tmp_path, engine=engine, quiet=True, retry_failed=True).ran == 6


def test_the_cross_check_through_the_services_finds_the_same_figures(engine, tmp_path):
    spec = write_spec(tmp_path / "check.toml", {"name": "check", "seeds": [3]}, [
        {"name": "controller.kp", "values": [2.0]},
        {"name": "soil.shear_modulus", "values": [0.008]},
        {"name": "soil.friction_angle_deg", "values": [36.0]},
        {"name": "scenario.distance_m", "values": [1.2]},
    ])
    result = run_sweep(spec, tmp_path, engine=engine, quiet=True, check=1)
    assert result.check["checked"] == result.check["equal"] == 1, result.check
    assert json.loads((tmp_path / "check.json").read_text())["equal"] == 1
    assert (tmp_path / "check" / "trial-0" / "run.mcap").exists()
    # a row that is not what the services give is caught
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "trials.parquet")
    y = table.column("y_final").to_pylist()
    table = table.set_column(table.schema.get_field_index("y_final"), "y_final",
                             pa.array([v + 1e-12 for v in y]))
    pq.write_table(table, tmp_path / "trials.parquet")
    loaded = load_spec(spec)
    again = cross_check(tmp_path, loaded, expand(loaded), 1, quiet=True)
    assert again["equal"] == 0 and list(again["trials"][0]["differences"]) == ["y_final"]


def test_the_report_tables_and_figures(full):
    from services.lab.sweep_report import write_report

    out, _ = full
    text = write_report(out)
    assert "12 of 12 trials ok" in text and "## Against `soil.friction_angle_deg`" in text
    assert "| 36 | decel | 3 |" in text and "| 39 | kinematic | 3 |" in text
    report = out / "report"
    assert (report / "soil_friction_angle_deg.png").stat().st_size > 1000
    assert (report / "report.md").read_text().strip() == text.strip()
    lines = (report / "by_param.csv").read_text().splitlines()
    assert lines[0] == "param,level,x,mode,n,metric,unit,mean,std" and len(lines) > 10
    from markdown_it import MarkdownIt  # a Markdown reader we did not write: the tables render

    tokens = MarkdownIt("commonmark").enable("table").parse(text)
    headers = [t for i, t in enumerate(tokens) if t.type == "inline" and tokens[i - 1].type == "th_open"]
    assert "|final Y| [m]" in [h.content for h in headers] and "max |Y| [m]" in [h.content for h in headers]
    cells_per_row, row = [], 0
    for t in tokens:
        if t.type == "tr_open":
            row = 0
        elif t.type in ("th_open", "td_open"):
            row += 1
        elif t.type == "tr_close":
            cells_per_row.append(row)
    assert cells_per_row and set(cells_per_row) == {3 + 8}, cells_per_row  # level, mode, n, metrics


def test_rover_sweep_report_and_its_usage_errors(full, tmp_path):
    from services.cli import main

    assert main(["sweep", "report", str(full[0])]) == 0
    assert main(["sweep", "report"]) == 2
    assert main(["sweep", "report", str(tmp_path)]) == 2  # not a sweep directory: one line
    assert main(["sweep", str(CONFIG_DIR / "sweeps" / "kp-cohesion.toml")]) == 2  # no --out


def test_calibrate_evaluates_on_the_engine_as_in_process(engine):
    from services.lab.objective import evaluate
    from services.plant.params import load_vehicle
    from services.plant.scenario import load_scenario
    from services.plant.terramechanics import load_soil

    scenario = override(load_scenario(), calibration="")
    base = (load_soil(scenario.soil), load_vehicle(scenario.rover))
    serial = evaluate(*base, scenario, seeds=(0, 1), distance_m=1.5)
    parallel = evaluate(*base, scenario, seeds=(0, 1), distance_m=1.5, engine=engine)
    assert parallel == serial  # the cells, residuals, objective and final Y, exactly


def test_engine_simulate_batch_returns_the_runs_of_simulate_batch(engine):
    from services.lab.closed_loop import TrialSpec
    from services.plant.scenario import load_scenario

    scenario = load_scenario()
    trials = [TrialSpec("decel", 0.5, 4), TrialSpec("open", 0.3, 5), TrialSpec("kinematic", 0.7, 6)]
    remote = engine.simulate_batch(scenario, trials, distance_m=1.0)
    local = simulate_batch(scenario, trials, distance_m=1.0)
    for a, b in zip(remote, local):
        assert a.truths == b.truths and a.commands == b.commands and a.statuses == b.statuses
        assert a.wrenches == b.wrenches and a.ft == b.ft and a.wrenches  # the report's forces


# ------------------------------------------------------------------------------- specs

def spec(method="grid", params=(), **sweep):
    return spec_from_dict({"sweep": {"name": "s", "scenario": SCENARIO, "method": method,
                                     "seeds": [0]} | sweep, "param": list(params)})


def test_a_grid_crosses_its_factors_first_slowest_and_every_point_gets_every_seed():
    s = spec(params=[{"name": "controller.kp", "values": [1.0, 2.0]},
                     {"name": "soil.cohesion", "range": [0.0, 100.0], "count": 3}],
             seeds=None, replicates=2, first_seed=5)
    assert points(s) == [{"controller.kp": k, "soil.cohesion": c}
                         for k in (1.0, 2.0) for c in (0.0, 50.0, 100.0)]
    trials = expand(s)
    assert [(t.point, t.seed) for t in trials] == [(p, seed) for p in range(6) for seed in (5, 6)]
    assert trials[3].setup.soil.cohesion == 50.0 and trials[3].setup.controller.kp == 1.0
    assert len({t.key for t in trials}) == 12


@pytest.mark.parametrize("method", ["lhs", "random"])
def test_sampled_specs_are_deterministic_within_their_ranges(method):
    params = [{"name": "controller.kp", "range": [0.5, 6.0]},
              {"name": "soil.shear_modulus", "range": [0.004, 0.02], "log": True},
              {"name": "controller.mode", "values": ["decel", "open"]}]
    a = points(spec(method, params, samples=8, seed=1))
    assert a == points(spec(method, params, samples=8, seed=1))
    assert a != points(spec(method, params, samples=8, seed=2))
    assert len(a) == 16 and [p["controller.mode"] for p in a] == ["decel"] * 8 + ["open"] * 8
    draws = [(p["controller.kp"], p["soil.shear_modulus"]) for p in a[:8]]
    assert draws == [(p["controller.kp"], p["soil.shear_modulus"]) for p in a[8:]]
    assert all(0.5 <= k <= 6.0 and 0.004 <= g <= 0.02 for k, g in draws)
    if method == "lhs":  # one draw in each eighth of each range
        assert sorted(int((k - 0.5) / 5.5 * 8) for k, _ in draws) == list(range(8))


def test_together_paths_take_their_factors_value_index_by_index_not_crossed():
    s = spec(params=[{"name": "soil.friction_angle_deg", "values": [36.0, 39.0],
                      "together": {"soil.cohesion": [10.0, 20.0], "controller.kp": [1.0, 2.0]}},
                     {"name": "controller.mode", "values": ["decel", "open"]}])
    assert param_names(s) == ["soil.friction_angle_deg", "soil.cohesion", "controller.kp",
                              "controller.mode"]
    assert points(s) == [{"soil.friction_angle_deg": phi, "soil.cohesion": c, "controller.kp": k,
                          "controller.mode": m}
                         for phi, c, k in ((36.0, 10.0, 1.0), (39.0, 20.0, 2.0))
                         for m in ("decel", "open")]
    trials = expand(s)
    assert [(t.setup.soil.friction_angle_deg, t.setup.soil.cohesion, t.setup.controller.kp)
            for t in trials] == [(36.0, 10.0, 1.0)] * 2 + [(39.0, 20.0, 2.0)] * 2
    assert trials[2].values["soil.cohesion"] == 20.0  # a column of the rows


@pytest.mark.parametrize("together, match", [
    ({"soil.cohesion": [1.0]}, r"needs one value per value of `values` \(2\)"),
    ({"soil.cohesion": [1.0, -1.0]}, r"`soil\.cohesion` = -1\.0: Expected `float` >= 0"),
    ({"soil.friction_angle_deg": [1.0, 2.0]}, r"is varied twice"),
    ({"terrain.x": [1.0, 2.0]}, r"no such part"),
])
def test_bad_together_paths_are_refused_naming_the_param(together, match):
    with pytest.raises(ConfigError, match=match):
        spec(params=[{"name": "soil.friction_angle_deg", "values": [36.0, 39.0],
                      "together": together}])
    with pytest.raises(ConfigError, match=r"needs one value per value of `values` \(0\)"):
        spec("lhs", [{"name": "soil.cohesion", "range": [0.0, 1.0],
                      "together": {"controller.kp": [1.0]}}], samples=2)


def test_a_spec_recorded_without_an_optional_field_is_the_same_spec():
    s = spec(params=[{"name": "controller.kp", "values": [1.0, 2.0]}])
    recorded = s.to_dict()
    for p in recorded["param"]:
        del p["together"]  # a manifest of a version before `together`
    assert s.same_as(recorded) and s.same_as(s.to_dict())
    assert not s.same_as(spec(params=[{"name": "controller.kp", "values": [1.0]}]).to_dict())
    assert not s.same_as(None) and not s.same_as({"sweep": 1})


def test_an_int_field_gets_whole_values_and_rover_paths_reach_list_items():
    trials = expand(spec(params=[{"name": "rover.wheel.1.grouser_count", "range": [4.0, 30.0],
                                  "count": 3}]))
    assert [t.setup.params.wheel[1].grouser_count for t in trials] == [4, 17, 30]
    assert all(t.setup.params.wheel[0] == trials[0].setup.params.wheel[0] for t in trials)


@pytest.mark.parametrize("param, match", [
    ({"name": "controller.kpp", "values": [1.0]}, r"`controller\.kpp` has no field `kpp`"),
    ({"name": "soil.cohesion", "values": [-1.0]}, r"`soil\.cohesion` = -1\.0: Expected `float` >= 0"),
    ({"name": "terrain.slope", "values": [1.0]}, r"no such part `terrain`"),
    ({"name": "scenario.soil_variation", "range": [0.0, 1.0]}, r"a grid range needs `count`"),
    ({"name": "controller.mode", "values": [3]}, r"Expected `str`, got `int`"),
    ({"name": "scenario.seed", "values": [1]}, r"\[sweep\] `seeds`"),
    ({"name": "controller.kp", "range": [2.0, 1.0], "count": 2}, r"is empty"),
])
def test_a_bad_param_is_refused_naming_the_spec_and_the_param(tmp_path, param, match):
    path = write_spec(tmp_path / "bad.toml", {"name": "bad", "seeds": [0]}, [param])
    with pytest.raises(ConfigError, match=r"bad\.toml.*" + match):
        load_spec(path)


def test_a_bad_sweep_section_is_refused_naming_the_field(tmp_path):
    with pytest.raises(ConfigError, match=r"exactly one of `seeds`"):
        spec(replicates=3)
    with pytest.raises(ConfigError, match=r"needs `samples`"):
        spec("lhs", [{"name": "controller.kp", "range": [1.0, 2.0]}])
    path = write_spec(tmp_path / "typo.toml", {"name": "typo", "seeds": [0], "batchsize": 4}, [])
    with pytest.raises(ConfigError, match=r"typo\.toml.*unknown field `batchsize`"):
        load_spec(path)
    path = write_spec(tmp_path / "neg.toml", {"name": "neg", "seeds": [0], "batch_size": 0}, [])
    with pytest.raises(ConfigError, match=r"neg\.toml.*batch_size"):
        load_spec(path)


def test_a_directory_resumes_only_its_own_spec(full, twelve, tmp_path):
    other = write_spec(tmp_path / "other.toml", {"name": "twelve", "seeds": [0, 1], "batch_size": 4},
                       TWELVE)
    with pytest.raises(ConfigError, match="another sweep spec"):
        run_sweep(other, full[0], quiet=True)


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "sweeps").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_sweep_specs_load(path):
    loaded = load_spec(f"sweeps/{path.name}")
    trials = expand(loaded)
    assert trials and all(t.setup is not None for t in trials)
    assert msgspec.convert(loaded.to_dict(), dict)  # what the manifest records


# --------------------------------------------------------------------- the compose profile

def _compose() -> dict:
    import yaml

    return yaml.safe_load((Path(__file__).resolve().parent.parent / "docker-compose.yml").read_text())["services"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_compose_sweep_profile_runs_a_sweep_on_its_scheduler_and_workers(tmp_path):
    """The profile's scheduler, worker and sweep commands, started as local processes (no
    Docker engine here) with the scheduler on a free loopback port and a tiny spec."""
    services = _compose()
    profiled = {name for name, s in services.items() if "profiles" in s}
    assert profiled == {"dask-scheduler", "dask-worker", "sweep"}
    assert all(services[n]["profiles"] == ["sweep"] for n in profiled)
    sweep = services["sweep"]["command"]
    assert sweep[0] == "sweep" and sweep[1] == "${SWEEP_SPEC:-sweeps/kp-cohesion.toml}"
    assert load_spec("sweeps/kp-cohesion.toml")  # the default spec is in the image's configs
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"

    def local(argv):
        return [a.replace("tcp://dask-scheduler:8786", address).replace("8786", str(port))
                .replace("0.0.0.0", "127.0.0.1").replace("${SWEEP_WORKERS:-2}", "1")
                .replace("/app/runs", str(tmp_path)) for a in argv]

    dask = str(Path(sys.executable).parent / "dask")  # the entrypoint the image runs
    scheduler_argv = local(services["dask-scheduler"]["command"])
    worker_argv = local(services["dask-worker"]["command"])
    assert services["dask-scheduler"]["entrypoint"] == services["dask-worker"]["entrypoint"] == ["dask"]
    assert scheduler_argv[0] == "scheduler" and worker_argv[0] == "worker"
    spec = write_spec(tmp_path / "tiny.toml", {"name": "tiny", "seeds": [0, 1]},
                      [{"name": "scenario.distance_m", "values": [0.5]}])
    sweep_argv = local(sweep)
    sweep_argv[1] = str(spec)
    logs = [open(tmp_path / f"{n}.log", "w") for n in ("scheduler", "worker", "sweep")]
    procs = []
    try:
        procs.append(subprocess.Popen([dask, *scheduler_argv], stdout=logs[0], stderr=subprocess.STDOUT))
        procs.append(subprocess.Popen([dask, *worker_argv], stdout=logs[1], stderr=subprocess.STDOUT))
        done = subprocess.run([sys.executable, "-m", "services.cli", *sweep_argv],
                              capture_output=True, text=True, timeout=240)
        assert done.returncode == 0, done.stdout + done.stderr + (tmp_path / "worker.log").read_text()
        assert "2/2 trials ok" in done.stdout and "1/1 trials equal" in done.stdout
        assert read_rows(tmp_path / "sweep").num_rows == 2
    finally:
        for proc in reversed(procs):
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in logs:
            log.close()
