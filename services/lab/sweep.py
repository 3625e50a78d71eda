"""`rover sweep`: many trials of the in-process closed loop on Dask distributed.

``rover sweep SPEC.toml --out DIR`` expands a sweep spec (services.lab.sweep_spec: a base
scenario and the parameters to vary) into trials, groups the trials that share a setup
(everything but the seed, the controller mode and v_ref) into batches of
``[sweep] batch_size`` and runs each batch as one task, one
services.lab.closed_loop.simulate_batch call, on a Dask cluster: a LocalCluster of
``--workers N`` processes (default: one per core) started and stopped by the sweep, or the
scheduler given by ``--scheduler tcp://HOST:8786``. A worker keeps the wheel-soil tables it
has built (:class:`TableCache`, a worker plugin: each soil's table is built once per worker,
not once per trial) and returns one row of figures per trial (:func:`trial_metrics`).

Results: ``DIR/trials.parquet``, one row per trial (the varied parameters, the seed, mode
and v_ref, the run's figures, entrapment flags, wall time, the worker), and
``DIR/manifest.json`` (the spec, the package versions, the commit, the counts). Rows are
written as they arrive, one Parquet part per batch in ``DIR/parts/``, and merged into
trials.parquet at the end, also after a Ctrl-C or a crash of the driver (the next run
merges what a killed one left), so no finished row is lost. A re-run of the same spec
resumes: trials whose row is in DIR are skipped (``--retry-failed`` runs failed ones again).
A failing trial (a refused combination, an error in the closed loop) is a row with
``ok = false`` and its ``error``; the sweep goes on.

The cross-check (``--check N``, default 1): N trials drawn at random from the finished ones
are run again through the services in lockstep (`rover plant`, `rover sensors`,
`rover controller`, `rover logger` as processes, services.up.Stack and service_commands,
on config files written from the trial's setup) and their figures, recomputed from the
log, must equal the row's exactly (``DIR/check.json``; exit status 1 if not).

``rover sweep report DIR``: tables and figures of the metrics against the varied
parameters (services.lab.sweep_report). ``rover calibrate`` evaluates on the same engine
(:class:`Engine`, :meth:`Engine.simulate_batch`). See docs/sweep.md.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.metadata
import json
import logging
import os
import platform
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence

import msgspec
import numpy as np

from schemas.messages import STOP, ControllerStatus, Truth, WheelCommand, Wrench
from services.config import ConfigError
from services.lab.analysis import RunRecorder, active_truths, heading_errors, summarise
from services.lab.closed_loop import TrialSpec, simulate_batch
from services.lab.sweep_spec import (Setup, SweepSpec, Trial, expand, load_spec, param_names,
                                     setup_digest)
from services.plant.params import VehicleParams
from services.plant.terramechanics import Soil, WheelTable
from services.sensors.config import FtConfig

__all__ = ["Engine", "TableCache", "PLUGIN", "METRICS", "RUN_COLUMNS", "trial_metrics",
           "run_batch", "batches", "SweepResult", "run_sweep", "run_serial", "read_rows",
           "merge_parts", "cross_check", "write_setup", "configure", "main"]

PLUGIN = "rover-wheel-tables"
# Dask settings of the LocalCluster it starts (the scheduler in this process, the workers
# and their nannies): no statistical profiler (it samples the task's stack every 10 ms, for a
# dashboard the sweep does not start); the event-loop watchdog tick, the system monitor and
# the nanny's memory poll at 1 s, 5 s, 1 s instead of 20 ms, 0.5 s, 0.1 s (each costs CPU on
# the cores the trials run on, for diagnostics nobody reads); no work stealing (at most two
# batches per worker thread are in flight, so no queue is long enough to steal from).
# Together they take the cluster's own CPU from ~15 % to ~10 % of a sweep of 1 m trials
# (bench/sweep.py).
WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.work-stealing": False,
}
WORKER_WAIT_S = 300.0  # a given scheduler's first worker must join within this [s]
TABLES_PER_WORKER = 8  # wheel tables a worker keeps (EX1's two geometries: ~3.2 MB each)

# The figures of a trial (trial_metrics), in this order, with their Parquet types; what the
# cross-check compares. Path, deviation, heading [m, rad]; commands [m/s]; forces [N];
# sinkage [m]; slip [-]; energy [J]. Sides pool every wheel of the side over the active
# traversal (services.lab.analysis); the peaks are over the whole run and every wheel. Against
# the scenario's path (Y = 0 without one): the progress along it at the end and the largest
# cross-track error; the wheels' positive work on the soil from the truth
# (services.lab.entrapment.wheel_work: the logged wheel states can miss one); the mean
# commanded v_left - v_right of the controller's statuses (> 0: the left side commanded faster).
_SIDE = (("fx_mean", "f"), ("fx_std", "f"), ("fz_mean", "f"), ("fz_std", "f"),
         ("slip_mean", "f"), ("slip_max", "f"), ("sinkage_mean", "f"), ("sinkage_max", "f"),
         ("entrapped", "b"))
METRICS: tuple[tuple[str, str], ...] = (
    ("duration_s", "f"), ("path_m", "f"), ("completed", "b"), ("x_final", "f"),
    ("y_final", "f"), ("y_max_abs", "f"), ("heading_error_final", "f"),
    ("heading_error_max_abs", "f"), ("heading_error_mean", "f"), ("cmd_max", "f"),
    ("stuck", "b"), ("entrapped", "b"), ("sinkage_peak", "f"), ("slip_peak", "f"),
    ("progress_m", "f"), ("cross_track_max_m", "f"), ("energy_j", "f"), ("cmd_diff_mean", "f"),
    *((f"{side}_{name}", t) for side in ("left", "right") for name, t in _SIDE),
    ("truths", "i"), ("digest", "s"),
)
METRIC_NAMES = tuple(name for name, _ in METRICS)
# Columns about how a row was made (not compared): the trial's share of its batch's wall
# time and of its CPU time (the task's thread; less than the wall time on a busy machine)
# [s], the batch, its size, the worker, whether the batch built its wheel table.
RUN_COLUMNS: tuple[tuple[str, str], ...] = (
    ("wall_s", "f"), ("cpu_s", "f"), ("batch", "i"), ("batch_size", "i"), ("worker", "s"),
    ("table_built", "b"))
BASE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("trial", "i"), ("point", "i"), ("seed", "i"), ("key", "s"), ("mode", "s"),
    ("v_ref", "f"), ("ok", "b"), ("error", "s"))


# ------------------------------------------------------------------------ per-worker tables

try:  # the plugin base class (distributed is a dependency; the cache also works without it)
    from distributed import WorkerPlugin as _PluginBase
except ImportError:  # pragma: no cover
    _PluginBase = object


class TableCache(_PluginBase):
    """Wheel-soil tables by (soil, wheel geometries, grid), built on first use and kept
    (least recently used out after ``size``). As a Dask worker plugin (registered under
    :data:`PLUGIN`) each worker holds its own; outside a worker, one per process."""

    idempotent = True  # registering again (a second sweep on the same cluster) keeps it

    def __init__(self, size: int = TABLES_PER_WORKER):
        super().__init__()
        self.size = size
        self.tables: OrderedDict[str, WheelTable] = OrderedDict()
        self.built = 0
        self._lock = threading.Lock()

    def __getstate__(self):  # sent to each worker empty (a lock does not pickle)
        return {"size": self.size}

    def __setstate__(self, state):
        self.__init__(state["size"])

    def setup(self, worker=None) -> None:
        self.tables.clear()

    def teardown(self, worker=None) -> None:
        self.tables.clear()

    def get(self, soil: Soil, params: VehicleParams) -> tuple[WheelTable, bool]:
        """The table for ``params``' wheel geometries on ``soil`` and whether it was built now."""
        geometries = params.wheel_geometries()[0]
        key = hashlib.sha256(msgspec.json.encode([soil, list(geometries), params.table])).hexdigest()
        with self._lock:
            table = self.tables.get(key)
            if table is not None:
                self.tables.move_to_end(key)
                return table, False
        table = WheelTable.build(soil, geometries, params.table)
        with self._lock:
            self.tables[key] = table
            self.built += 1
            while len(self.tables) > self.size:
                self.tables.popitem(last=False)
        return table, True


_LOCAL_TABLES = TableCache()


def _worker():
    try:
        from distributed import get_worker

        return get_worker()
    except (ImportError, ValueError):
        return None


def tables() -> TableCache:
    """This worker's table cache (this process's outside a Dask worker)."""
    worker = _worker()
    if worker is not None:
        cache = worker.plugins.get(PLUGIN)
        if cache is not None:
            return cache
    return _LOCAL_TABLES


def _worker_name() -> str:
    worker = _worker()
    return worker.address if worker is not None else f"local:{os.getpid()}"


# ------------------------------------------------------------------------------- engine

class Engine:
    """Dask distributed for the lab: a LocalCluster it starts (``workers`` processes of one
    thread each; default one per core) or a running scheduler (``scheduler``, e.g.
    ``tcp://host:8786``), or a given ``client``. Registers the per-worker table cache.
    Use as a context manager: closing stops what it started (the cluster) and only that."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None,
                 client=None, quiet: bool = True):
        from distributed import Client, LocalCluster

        self.cluster = None
        self._own_client = client is None
        if client is not None:
            self.client = client
        elif scheduler:
            self.client = Client(scheduler)
        else:
            n = workers or os.cpu_count() or 1
            import dask

            # SIGINT ignored: the workers inherit it, so a Ctrl-C reaches the driver only,
            # which cancels, closes the cluster and keeps every finished row. WORKER_CONFIG:
            # the cluster's own periodic work kept off the trials' cores.
            with _sigint_ignored(), dask.config.set(WORKER_CONFIG):
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=None,
                                            silence_logs=logging.ERROR if quiet else logging.WARNING)
            self.client = Client(self.cluster)
        self.client.register_plugin(TableCache(), name=PLUGIN)

    @property
    def address(self) -> str:
        return self.client.scheduler.address

    @property
    def threads(self) -> int:
        """Worker threads now (0 while no worker has joined a given scheduler)."""
        return sum(self.client.nthreads().values())

    def wait_for_workers(self, n: int = 1, timeout_s: float = 60.0) -> None:
        self.client.wait_for_workers(n, timeout=timeout_s)

    def close(self) -> None:
        """Close the client (if ours) and the cluster (if ours); idempotent."""
        if self._own_client and self.client is not None:
            try:
                self.client.close()
            except Exception:  # noqa: BLE001  (a dead scheduler: nothing left to close)
                pass
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None
        self.client = None if self._own_client else self.client

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def simulate_batch(self, scenario, trials: Sequence[TrialSpec], controller_config=None,
                       sensors_config=None, distance_m: float | None = None,
                       inputs: tuple[VehicleParams, Soil] | None = None) -> list[RunRecorder]:
        """services.lab.closed_loop.simulate_batch on the cluster: the trials split into
        one chunk per worker thread, each chunk one simulate_batch call on a worker (its
        table from the worker's cache); the same RunRecorders, bit for bit (truths,
        commands, controller statuses, wrenches and their F/T config), in order."""
        if not trials:
            return []
        from distributed import wait

        self.wait_for_workers(1, timeout_s=WORKER_WAIT_S)
        n = max(1, min(len(trials), self.threads))
        chunks = [list(c) for c in np.array_split(np.arange(len(trials)), n) if len(c)]
        futures = [self.client.submit(_simulate_chunk, scenario, [trials[i] for i in c],
                                      controller_config, sensors_config, distance_m, inputs,
                                      pure=False) for c in chunks]
        try:
            wait(futures)
            blobs = self.client.gather(futures)
        except BaseException:
            self.client.cancel(futures)
            raise
        decoder = msgspec.msgpack.Decoder(list[_Run])
        return [rec for blob in blobs for rec in map(_Run.recorder, decoder.decode(blob))]


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored while worker processes are spawned: an ignored signal stays ignored
    across exec, and Python then installs no KeyboardInterrupt handler, so the terminal's
    Ctrl-C (sent to the whole process group) does not kill the workers mid-task."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class _Run(msgspec.Struct, array_like=True):
    """A RunRecorder on the wire (worker to client): its messages and its F/T config."""

    truths: list[Truth]
    commands: list[WheelCommand]
    statuses: list[ControllerStatus]
    wrenches: list[Wrench]
    ft: FtConfig | None

    @classmethod
    def of(cls, rec: RunRecorder) -> "_Run":
        return cls(rec.truths, rec.commands, rec.statuses, rec.wrenches, rec.ft)

    def recorder(self) -> RunRecorder:
        rec = RunRecorder()
        rec.truths, rec.commands, rec.statuses = self.truths, self.commands, self.statuses
        rec.wrenches, rec.ft = self.wrenches, self.ft
        return rec


def _simulate_chunk(scenario, trials, controller_config, sensors_config, distance_m,
                    inputs) -> bytes:
    """On a worker: one simulate_batch call, the table from the worker's cache; the runs
    as MessagePack (floats exact; far cheaper to send than pickled structs)."""
    from services.plant.calibration import plant_inputs

    params, soil = inputs if inputs is not None else plant_inputs(scenario)
    table, _ = tables().get(soil, params)
    runs = simulate_batch(scenario, trials, controller_config, sensors_config, table,
                          distance_m, inputs=(params, soil))
    return msgspec.msgpack.encode([_Run.of(r) for r in runs])


# ----------------------------------------------------------------------- one trial's row

def trial_metrics(rec: RunRecorder, setup: Setup) -> dict:
    """The figures of one run (keys METRIC_NAMES): the report's run summary
    (services.lab.analysis.summarise, sides pooled over the active traversal), the mean
    heading error over the active traversal, whether the run completed its distance,
    entrapment, the peak sinkage and slip of any wheel over the whole run, the progress and
    largest cross-track error against the scenario's path, the wheels' work, the mean side
    command difference, the truth count and a digest of the truths and wheel commands (equal
    digests: equal runs, bit for bit)."""
    from services.lab.entrapment import reference_path, wheel_work
    from services.tracking import track

    truths = rec.truths
    rover = setup.params.layout
    psi_ref = setup.controller.psi_ref
    s = summarise(truths, rover, rec.commands, psi_ref)
    along, cross = track(reference_path(setup.scenario), truths)
    diffs = [x.v_left - x.v_right for x in rec.statuses if x.mode != STOP]  # not the watchdog's
    digest = hashlib.sha256(msgspec.msgpack.encode(truths))
    digest.update(msgspec.msgpack.encode([c.v for c in rec.commands]))
    row = {
        "duration_s": s.duration_s, "path_m": s.path_m,
        "completed": s.path_m >= setup.scenario.distance_m, "x_final": s.x_final,
        "y_final": s.y_final, "y_max_abs": s.y_max_abs,
        "heading_error_final": s.heading_error_final,
        "heading_error_max_abs": s.heading_error_max_abs,
        "heading_error_mean": float(np.mean(heading_errors(active_truths(truths), psi_ref))),
        "cmd_max": s.cmd_max, "stuck": s.stuck, "entrapped": s.left.entrapped or s.right.entrapped,
        "sinkage_peak": max(w.sinkage for t in truths for w in t.wheels),
        "slip_peak": max(w.slip for t in truths for w in t.wheels),
        "progress_m": float(along[-1]), "cross_track_max_m": float(np.abs(cross).max()),
        "energy_j": wheel_work(truths),
        "cmd_diff_mean": float(np.mean(diffs)) if diffs else 0.0,
        "truths": len(truths), "digest": digest.hexdigest()[:32],
    }
    for side, stats in (("left", s.left), ("right", s.right)):
        for name, _ in _SIDE:
            row[f"{side}_{name}"] = getattr(stats, name)
    return row


def _error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def run_batch(setup: Setup, trials: Sequence[tuple[int, str, TrialSpec]], batch: int = 0) -> dict:
    """Run one batch (trials of one setup: ``(index, key, TrialSpec)``) on this worker.

    One simulate_batch call; if it raises, each trial again alone, so that one failing
    trial is recorded with its error and the others still give their rows. Returns
    ``{"rows": [...], "worker", "wall_s", "table_built"}``; a row holds ``trial``,
    ``key``, ``ok``, ``error``, the figures (trial_metrics) and the run columns."""
    start = time.perf_counter()
    cpu = time.thread_time()
    specs = [t for _, _, t in trials]
    results: list[tuple[RunRecorder | None, str]]
    built = False
    try:
        table, built = tables().get(setup.soil, setup.params)
        runs = simulate_batch(setup.scenario, specs, setup.controller, setup.sensors, table,
                              inputs=(setup.params, setup.soil))
        results = [(r, "") for r in runs]
    except Exception as exc:  # noqa: BLE001  (recorded per trial, the sweep goes on)
        if len(specs) == 1:
            results = [(None, _error(exc))]
        else:
            results = []
            for spec in specs:
                try:
                    table, b = tables().get(setup.soil, setup.params)
                    built = built or b
                    results.append((simulate_batch(setup.scenario, [spec], setup.controller,
                                                   setup.sensors, table,
                                                   inputs=(setup.params, setup.soil))[0], ""))
                except Exception as one:  # noqa: BLE001
                    results.append((None, _error(one)))
    rows = []
    for (index, key, spec), (rec, error) in zip(trials, results):
        row = {"trial": index, "key": key, "ok": not error, "error": error}
        if rec is not None:
            try:
                row.update(trial_metrics(rec, setup))
            except Exception as exc:  # noqa: BLE001
                row.update(ok=False, error=_error(exc))
        rows.append(row)
    wall = time.perf_counter() - start
    cpu = time.thread_time() - cpu
    worker = _worker_name()
    for row in rows:
        row.update(wall_s=wall / len(rows), cpu_s=cpu / len(rows), batch=batch,
                   batch_size=len(rows), worker=worker, table_built=built)
    return {"rows": rows, "worker": worker, "wall_s": wall, "cpu_s": cpu, "table_built": built}


def _group_key(setup: Setup) -> str:
    """Trials of one batch share everything but the seed, the mode and v_ref."""
    controller = msgspec.structs.replace(setup.controller, mode="open", v_ref=0.0)
    return setup_digest(msgspec.structs.replace(setup, controller=controller), 0)


def batches(trials: Sequence[Trial], size: int) -> list[tuple[Setup, list[Trial]]]:
    """The runnable trials in batches of at most ``size`` trials of one setup (but seed,
    mode and v_ref), in the order of their first trial."""
    groups: dict[str, list[Trial]] = {}
    for t in trials:
        if t.setup is not None:
            groups.setdefault(_group_key(t.setup), []).append(t)
    out = []
    for group in groups.values():
        for i in range(0, len(group), size):
            chunk = group[i:i + size]
            out.append((chunk[0].setup, chunk))
    out.sort(key=lambda b: b[1][0].index)
    return out


def _refs(chunk: Sequence[Trial]) -> list[tuple[int, str, TrialSpec]]:
    return [(t.index, t.key, t.spec) for t in chunk]


# ------------------------------------------------------------------------------ parquet

def _arrow_type(code: str):
    import pyarrow as pa

    return {"f": pa.float64(), "i": pa.int64(), "b": pa.bool_(), "s": pa.string()}[code]


def _value_type(values) -> str:
    kinds = {type(v) for v in values}
    if kinds <= {bool}:
        return "b"
    if kinds <= {int}:
        return "i"
    if kinds <= {int, float}:
        return "f"
    return "s"


def schema(trials: Sequence[Trial], names: Sequence[str]):
    """The Parquet schema of a sweep's rows: the base columns, one per varied param (named
    by its path, typed by its values), the figures, the run columns."""
    import pyarrow as pa

    params = [(n, _value_type([t.values[n] for t in trials])) for n in names]
    cols = [*BASE_COLUMNS, *params, *METRICS, *RUN_COLUMNS]
    return pa.schema([(n, _arrow_type(c)) for n, c in cols])


def _row_base(t: Trial) -> dict:
    row = {"trial": t.index, "point": t.point, "seed": t.seed, "key": t.key}
    if t.setup is not None:
        row.update(mode=t.setup.controller.mode, v_ref=t.setup.controller.v_ref)
    row.update({name: (str(v) if isinstance(v, (list, dict)) else v) for name, v in t.values.items()})
    return row


def _write_part(parts: Path, rows: list[dict], sch, tag: str) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts.mkdir(parents=True, exist_ok=True)
    path = parts / f"part-{time.time_ns()}-{tag}.parquet"
    tmp = path.with_suffix(".tmp")
    pq.write_table(pa.Table.from_pylist(rows, schema=sch), tmp)
    os.replace(tmp, path)  # a part is whole or absent
    return path


def read_rows(out: Path):
    """Every row in DIR: trials.parquet and the parts not yet merged (a pyarrow Table,
    one row per key: a later row replaces an earlier one), or None."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = ([out / "trials.parquet"] if (out / "trials.parquet").exists() else []) + \
        sorted((out / "parts").glob("part-*.parquet"))
    if not files:
        return None
    tables = [pq.read_table(f) for f in files]
    table = pa.concat_tables(tables, promote_options="default")
    keys = table.column("key").to_pylist()
    last = {k: i for i, k in enumerate(keys)}
    keep = sorted(last.values())
    table = table.take(pa.array(keep, pa.int64()))
    return table.sort_by("trial")


def merge_parts(out: Path, keys: set[str] | None = None, sch=None) -> int:
    """Merge DIR/parts into DIR/trials.parquet (atomically), then remove the parts;
    ``keys``: keep only these trials' rows (the current spec's). Returns the row count."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = sorted((out / "parts").glob("part-*.parquet"))
    table = read_rows(out)
    if table is None:
        return 0
    if keys is not None:
        mask = [k in keys for k in table.column("key").to_pylist()]
        table = table.filter(pa.array(mask, pa.bool_()))
    if sch is not None:
        table = table.select(sch.names).cast(sch)
    tmp = out / "trials.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out / "trials.parquet")
    for p in parts:
        p.unlink(missing_ok=True)
    try:
        (out / "parts").rmdir()  # empty now (a part written meanwhile keeps it)
    except OSError:
        pass
    return table.num_rows


# ----------------------------------------------------------------------------- manifest

VERSIONED = ("rover-stack", "numpy", "numba", "scipy", "msgspec", "dask", "distributed",
             "pyarrow", "eclipse-zenoh", "tqdm")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def commit() -> dict:
    """The commit of the checkout the code runs from (and whether it has changes)."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return {"commit": "unknown (not a git checkout)"}
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown (no git)"}


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)


# -------------------------------------------------------------------------------- sweep

@dataclass
class SweepResult:
    """What a run of the sweep did: trials in the spec, rows in DIR (ok, failed), trials
    run now, the wall time [s], whether it was interrupted, the cross-check's result."""

    trials: int
    ok: int
    failed: int
    ran: int
    wall_s: float
    interrupted: bool = False
    check: dict = field(default_factory=dict)


def _finished(out: Path, retry_failed: bool) -> set[str]:
    table = read_rows(out)
    if table is None:
        return set()
    keys = table.column("key").to_pylist()
    ok = table.column("ok").to_pylist()
    return {k for k, good in zip(keys, ok) if good or not retry_failed}


def _progress(total: int, quiet: bool, name: str):
    if quiet or total == 0:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="trial", desc=f"sweep {name}", file=sys.stderr,
                dynamic_ncols=True, smoothing=0.05)


def run_sweep(spec: SweepSpec | str | Path, out: Path, engine: Engine | None = None,
              scheduler: str | None = None, workers: int | None = None,
              retry_failed: bool = False, quiet: bool = False, check: int = 0,
              on_batch: Callable[[int, dict], None] | None = None,
              command: str = "rover sweep (API)") -> SweepResult:
    """Run (or resume) the sweep of ``spec`` into ``out``; see the module docstring.

    ``engine``: a running Engine to use (left running); else one is started from
    ``scheduler`` / ``workers`` and closed at the end (also on Ctrl-C). ``on_batch(n,
    result)`` is called after each batch's part is written (n: batches done now).
    ``check``: trials to cross-check through the services at the end (0: none).
    """
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if not spec.same_as(old.get("spec")):
            raise ConfigError(f"{out}: holds the rows of another sweep spec ({old.get('spec_file')}); "
                              "a re-run resumes only the same spec: use another --out")
    started = time.monotonic()
    trials = expand(spec)
    names = param_names(spec)
    sch = schema(trials, names)
    keys = {t.key for t in trials}
    done = _finished(out, retry_failed)
    todo = [t for t in trials if t.key not in done]
    manifest = {
        "sweep": spec.sweep.name, "spec_file": spec.origin, "spec": spec.to_dict(),
        "params": names, "trials": len(trials), "points": len({t.point for t in trials}),
        "command": command, "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "versions": versions(), **commit(), "status": "running",
        "engine": {"scheduler": scheduler or (engine.address if engine else "LocalCluster"),
                   "workers": workers},
    }
    _write_json(manifest_path, manifest)
    refused = [t for t in todo if t.setup is None]
    if refused:  # refused combinations: rows at once, nothing to run
        _write_part(out / "parts", [_row_base(t) | {"ok": False, "error": t.error}
                                    for t in refused], sch, "refused")
    work = batches(todo, spec.sweep.batch_size)
    counter = [len(refused)]  # trials run now (rows written), also when interrupted
    interrupted = False
    bar = _progress(sum(len(c) for _, c in work), quiet, spec.sweep.name)
    own = None
    try:
        if work:
            if engine is None:
                own = engine = Engine(scheduler, workers)
            _run_batches(engine, work, out, sch, bar, on_batch, counter)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if bar is not None:
            bar.close()
        if own is not None:
            own.close()  # the cluster it started, also on Ctrl-C
        rows = merge_parts(out, keys, sch)
        table = read_rows(out)
        ok = sum(table.column("ok").to_pylist()) if table is not None else 0
        manifest.update(status="interrupted" if interrupted else "complete",
                        finished=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                        rows=rows, ok=ok, failed=rows - ok, ran=counter[0],
                        wall_s=time.monotonic() - started,
                        engine=manifest["engine"] | {"threads": _threads(engine)})
        _write_json(manifest_path, manifest)
        if interrupted:
            print(f"\nsweep: interrupted, {rows} of {len(trials)} done (in {out}); the same "
                  "command resumes, `rover sweep report` reports them", file=sys.stderr, flush=True)
    result = SweepResult(len(trials), ok, rows - ok, counter[0], time.monotonic() - started)
    if check:
        result.check = cross_check(out, spec, trials, check, quiet=quiet)
        manifest["check"] = result.check
        _write_json(manifest_path, manifest)
    return result


def _threads(engine: Engine | None):
    try:
        return engine.threads if engine is not None and engine.client is not None else None
    except Exception:  # noqa: BLE001
        return None


def _run_batches(engine: Engine, work, out: Path, sch, bar, on_batch, counter: list[int]) -> None:
    """Submit the batches, at most two per worker thread in flight (so workers that join
    later get work and a Ctrl-C has little to cancel); write each result as it comes."""
    from distributed import as_completed

    client = engine.client
    engine.wait_for_workers(1, timeout_s=WORKER_WAIT_S)
    queue = list(enumerate(work))
    queue.reverse()
    pending = as_completed()
    inflight: dict = {}  # future key -> (future, batch number, its trials)

    def top_up():
        limit = max(2, 2 * engine.threads)
        while queue and len(inflight) < limit:
            b, (setup, chunk) = queue.pop()
            fut = client.submit(run_batch, setup, _refs(chunk), b, pure=False,
                                key=f"rover-sweep-batch-{b}-{chunk[0].key}")
            inflight[fut.key] = (fut, b, chunk)
            pending.add(fut)

    n = 0
    try:
        top_up()
        for fut in pending:
            _, b, chunk = inflight.pop(fut.key)
            try:
                result = fut.result()
                rows = {r["trial"]: r for r in result["rows"]}
            except Exception as exc:  # noqa: BLE001  (a lost worker, an unpicklable error)
                result = {"rows": [], "worker": "", "wall_s": 0.0, "table_built": False}
                rows = {t.index: {"ok": False, "error": _error(exc), "batch": b,
                                  "batch_size": len(chunk)} for t in chunk}
            _write_part(out / "parts", [_row_base(t) | rows[t.index] for t in chunk], sch,
                        f"{b:06d}")
            counter[0] += len(chunk)
            n += 1
            if bar is not None:
                bar.update(len(chunk))
            if on_batch is not None:
                on_batch(n, result)
            fut.release()
            top_up()
    except BaseException:  # Ctrl-C: nothing queued starts, what runs is cancelled
        queue.clear()
        client.cancel([f for f, _, _ in inflight.values()])
        raise


def run_serial(spec: SweepSpec | str | Path, trials: Sequence[Trial] | None = None,
               select: slice = slice(None)) -> list[dict]:
    """The batches of the spec (``select``: which of them; default all) run in this process,
    in order (no Dask): the rows a sweep would give (what bench/sweep.py times against the
    cluster)."""
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    trials = expand(spec) if trials is None else trials
    rows = []
    work = list(enumerate(batches(trials, spec.sweep.batch_size)))[select]
    for b, (setup, chunk) in work:
        result = run_batch(setup, _refs(chunk), b)
        by_trial = {r["trial"]: r for r in result["rows"]}
        rows += [_row_base(t) | by_trial[t.index] for t in chunk]
    rows.sort(key=lambda r: r["trial"])
    return rows


# ----------------------------------------------------------------------------- the check

def write_setup(setup: Setup, directory: Path) -> dict[str, Path]:
    """Config files of a trial's setup, as the services read them: a rover file (the whole
    VehicleParams, grouser factors applied), a soil file, a scenario naming both (no
    calibration: its soil and grouser are in them), a controller config (with the
    configs/controller.toml ``[guidance]`` the closed loop follows a path with) and a
    sensors config.
    Floats are written as Python's repr, so they read back exactly."""
    import tomli_w

    from services.controller.guidance import load_guidance_config

    directory.mkdir(parents=True, exist_ok=True)
    files = {name: (directory / f"{name}.toml").resolve()
             for name in ("rover", "soil", "scenario", "controller", "sensors")}
    scenario = msgspec.structs.replace(setup.scenario, rover=str(files["rover"]),
                                       soil=str(files["soil"]), calibration="")
    content = {"rover": msgspec.to_builtins(setup.params), "soil": msgspec.to_builtins(setup.soil),
               "scenario": {"scenario": msgspec.to_builtins(scenario)},
               "controller": {"controller": msgspec.to_builtins(setup.controller),
                              # the path guidance the in-process run used (closed_loop's default)
                              "guidance": msgspec.to_builtins(load_guidance_config())},
               "sensors": msgspec.to_builtins(setup.sensors)}
    for name, data in content.items():
        files[name].write_text("# written by rover sweep --check: the setup of one trial\n"
                               + tomli_w.dumps(data))
    return files


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _by_stamp(truths: list[Truth]) -> list[Truth]:
    """One truth per stamp (a lockstep plant may publish the first one twice)."""
    return sorted({t.stamp_ns: t for t in truths}.values(), key=lambda t: t.stamp_ns)


def _services_run(trial: Trial, directory: Path, endpoint: str) -> RunRecorder:
    """The trial through `rover plant/sensors/controller/logger` in lockstep; its log."""
    from services.lab.analysis import load_run
    from services.up import ServiceDied, Stack, service_commands

    files = write_setup(trial.setup, directory)
    mcap = directory / "run.mcap"
    mcap.unlink(missing_ok=True)  # the logger never overwrites
    cfg = trial.setup.controller
    commands = service_commands(endpoint, str(files["scenario"]), "lockstep", cfg.mode, cfg.v_ref,
                                trial.seed, str(mcap), rover_id=f"sweep-check-{trial.index}",
                                rover=str(files["rover"]))
    del commands["router"]
    commands["controller"] += ["--config", str(files["controller"])]
    commands["plant"] += ["--controller-config", str(files["controller"])]
    commands["sensors"] += ["--config", str(files["sensors"])]
    stack = Stack(commands, directory)
    try:
        for name in ("logger", "sensors", "controller", "plant"):
            stack.start(name)
        while stack.procs["plant"].poll() is None:
            stack.check()
            time.sleep(0.05)
        stack.check()
    finally:
        failures = stack.stop()
    if failures:
        raise ServiceDied(failures[0].service, failures[0].code, reason=str(failures[0]))
    rec = load_run(mcap)
    rec.truths = _by_stamp(rec.truths)
    return rec


def cross_check(out: Path, spec: SweepSpec, trials: Sequence[Trial], n: int,
                quiet: bool = False) -> dict:
    """Re-run ``n`` random finished trials through the services in lockstep and compare
    every figure (METRIC_NAMES) with its row exactly; writes DIR/check.json."""
    from services.up import Stack

    table = read_rows(out)
    ok = dict(zip(table.column("key").to_pylist(), table.column("ok").to_pylist())) \
        if table is not None else {}
    candidates = [t for t in trials if t.setup is not None and ok.get(t.key)]
    picked = random.Random(spec.sweep.seed).sample(candidates, min(n, len(candidates)))
    picked.sort(key=lambda t: t.index)
    wanted = {t.key for t in picked}
    rows = {r["key"]: r for r in table.filter(
        [k in wanted for k in table.column("key").to_pylist()]).to_pylist()} if picked else {}
    check_dir = out / "check"
    shutil.rmtree(check_dir, ignore_errors=True)
    check_dir.mkdir()
    endpoint = _free_endpoint()
    router = Stack({"router": ["router", "--listen", endpoint]}, check_dir)
    results = []
    router.start("router")
    try:
        router.wait_port("router", "127.0.0.1", int(endpoint.rsplit(":", 1)[1]))
        for t in picked:
            start = time.monotonic()
            entry = {"trial": t.index, "key": t.key, "seed": t.seed, "values": t.values}
            try:
                got = trial_metrics(_services_run(t, check_dir / f"trial-{t.index}", endpoint),
                                    t.setup)
                row = rows[t.key]
                diffs = {k: [row[k], got[k]] for k in METRIC_NAMES if row[k] != got[k]}
                entry.update(equal=not diffs, differences=diffs)
            except Exception as exc:  # noqa: BLE001
                entry.update(equal=False, error=_error(exc))
            entry["wall_s"] = time.monotonic() - start
            results.append(entry)
            if not quiet:
                print(f"check: trial {t.index} through the services: "
                      f"{'equal' if entry['equal'] else 'DIFFERENT'} "
                      f"({entry['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    finally:
        router.stop()
    summary = {"requested": n, "checked": len(results),
               "equal": sum(r["equal"] for r in results), "trials": results}
    _write_json(out / "check.json", summary)
    return summary


# ----------------------------------------------------------------------------------- CLI

def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC.toml|report",
                        help="the sweep spec (configs/sweeps/*.toml), or `report` "
                             "(rover sweep report DIR)")
    parser.add_argument("dir", nargs="?", type=Path, metavar="DIR",
                        help="report: the sweep directory")
    parser.add_argument("--out", type=Path, help="sweep directory (trials.parquet, manifest.json)")
    parser.add_argument("--scheduler", help="a running Dask scheduler, e.g. tcp://HOST:8786 "
                                            "(default: start a LocalCluster)")
    parser.add_argument("--workers", type=int,
                        help="LocalCluster worker processes (default: the core count)")
    parser.add_argument("--check", type=int, default=1, metavar="N",
                        help="re-run N random trials through the services in lockstep and "
                             "compare (default 1; 0: no cross-check)")
    parser.add_argument("--retry-failed", action="store_true",
                        help="resume: run failed trials again (default: keep their rows)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    if args.spec == "report":
        if args.dir is None:
            print("rover sweep report: give the sweep directory (rover sweep report DIR)",
                  file=sys.stderr)
            return 2
        from services.lab.sweep_report import write_report

        from services.lab.markdown import written

        write_report(args.dir)
        print(written(Path(args.dir) / "report"))
        return 0
    if args.out is None:
        print("rover sweep: --out DIR is required", file=sys.stderr)
        return 2
    if args.check < 0 or (args.workers is not None and args.workers < 1):
        print("rover sweep: --check must be >= 0 and --workers >= 1", file=sys.stderr)
        return 2
    command = "rover " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["sweep"] else "rover sweep"
    spec = load_spec(args.spec)
    result = run_sweep(spec, args.out, scheduler=args.scheduler, workers=args.workers,
                       retry_failed=args.retry_failed, quiet=args.quiet, check=args.check,
                       command=command)
    print(f"sweep {spec.sweep.name}: {result.ok}/{result.trials} trials ok, {result.failed} "
          f"failed ({result.ran} run now, {result.wall_s:.1f} s) -> {args.out / 'trials.parquet'}")
    if result.failed:
        table = read_rows(args.out)
        errors = [e for e, ok in zip(table.column("error").to_pylist(), table.column("ok").to_pylist())
                  if not ok]
        print(f"  first failure: {errors[0]}", file=sys.stderr)
    if result.check:
        c = result.check
        print(f"cross-check through the services: {c['equal']}/{c['checked']} trials equal "
              f"(-> {args.out / 'check.json'})")
        if c["equal"] != c["checked"]:
            return 1
    return 0
