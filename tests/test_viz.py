"""Rerun: the message -> picture mapping, `rover viz` live over Zenoh, `rover replay --rrd`;
the rover drawn from its file (EX1 and the six-wheel rover: body, wheels, per-wheel series)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections import Counter

import msgspec
import pytest

from tests.test_logger_support import publish, sample_stream


import rerun as rr  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from schemas.keys import Keys  # noqa: E402
from schemas.messages import ControllerStatus, Fault, Truth, WheelCommand, WheelState  # noqa: E402
from services.config import CONFIG_DIR  # noqa: E402
from services.logger.mcaplog import LogWriter  # noqa: E402
from services.rover import Rover, load_rover  # noqa: E402
from services.viz.view import RerunView  # noqa: E402
from tests.conftest import ROOT, accepts, free_port, wait_alive  # noqa: E402

KEYS = Keys()
EX1_FILE = CONFIG_DIR / "rovers" / "ex1.toml"
SIX_FILE = CONFIG_DIR / "rovers" / "six-wheel.toml"
EX1, SIX = load_rover(EX1_FILE), load_rover(SIX_FILE)
ROVERS = {"ex1": (EX1_FILE, EX1), "six-wheel": (SIX_FILE, SIX)}


def samples(path) -> tuple[Counter, set[str], list]:
    """Rows per temporal entity, the static entities, and the recording's blueprint stores."""
    reader = RrdReader(str(path))
    temporal, static = Counter(), set()
    for chunk in reader.stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            temporal[chunk.entity_path] += chunk.num_rows
    return temporal, static, list(reader.blueprints())


def _columns(batch) -> dict[str, list]:
    """A record batch's component columns by name (``Boxes3D:centers``), its sim_time [s]."""
    out = {}
    for name in batch.schema.names:
        if "RowId" in name or name.startswith("log_"):
            continue
        values = batch.column(name).to_pylist()
        out[name] = [v.total_seconds() for v in values] if name == "sim_time" else values
    return out


def static_values(path, entity: str) -> dict[str, list]:
    """The components of a static entity of an .rrd, by column name (``Boxes3D:centers``);
    the latest static log of each component."""
    found: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static and chunk.entity_path == entity:
            found.update({k: v[-1] for k, v in _columns(chunk.to_record_batch()).items()})
    if not found:
        raise KeyError(entity)
    return found


def rows(path, entity: str) -> list[dict]:
    """The temporal rows of an entity of an .rrd in sim_time order, each by column name."""
    out = []
    for chunk in RrdReader(str(path)).stream():
        if not chunk.is_static and chunk.entity_path == entity:
            cols = _columns(chunk.to_record_batch())
            out += [{k: v[i] for k, v in cols.items()} for i in range(chunk.num_rows)]
    return sorted(out, key=lambda r: r["sim_time"])


def blueprint_of(path) -> dict[str, dict]:
    """The .rrd's blueprint: every blueprint entity (``/time_panel``, ``/view/<id>/EyeControls3D``)
    with its components; views also by their space origin and name under ``views``."""
    reader = RrdReader(str(path))
    entities: dict[str, dict] = {}
    for chunk in reader.stream(store=list(reader.blueprints())[0]):
        entities.setdefault(chunk.entity_path, {}).update(
            {k: v[-1] for k, v in _columns(chunk.to_record_batch()).items()})
    views = {}
    for path_, comps in entities.items():
        if "ViewBlueprint:display_name" in comps:
            props = {p.rsplit("/", 1)[1]: c for p, c in entities.items() if p.startswith(path_ + "/")}
            views[comps["ViewBlueprint:display_name"][0]] = {
                "class": comps["ViewBlueprint:class_identifier"][0],
                "origin": comps["ViewBlueprint:space_origin"][0], **props}
    entities["views"] = views
    return entities


def viz_stream(n: int, rover: Rover = EX1):
    """``sample_stream`` with what the motor controllers report (a WheelState) every tick."""
    for key, msg in sample_stream(n, rover=rover):
        yield key, msg
        if isinstance(msg, WheelCommand):
            yield KEYS.state_wheels, WheelState(
                stamp_ns=msg.stamp_ns, seq=msg.seq, omega=[v / 0.1 for v in msg.v], v_rim=[0.9 * v for v in msg.v],
                torque=[1.0] * rover.count, at_torque_limit=[False] * rover.count)


def record(tmp_path, rover: Rover = EX1, n: int = 3, name: str = "v", scenario=None, extra=()):
    """An .rrd of ``viz_stream(n, rover=rover)`` (then ``extra`` messages) drawn by a RerunView
    (no decimation)."""
    from services.viz.node import open_recording

    rrd = tmp_path / f"{name}.rrd"
    rec = open_recording(rrd, None, recording_id=name, rover=rover)
    view = RerunView(rec, rover, scenario=scenario)
    for _, msg in viz_stream(n, rover=rover):
        view.log(msg)
    for msg in extra:
        view.log(msg)
    rec.flush()
    rec.disconnect()
    return rrd, view


PER_TRUTH = ["/plots/lateral/y", "/plots/slip", "/plots/slip_angle", "/plots/sinkage", "/plots/speed/rover",
             "/world/rover", "/world/trajectory/open", "/world/rover/wheels", "/world/rover/grousers", "/panel/wheels",
             "/panel/wheel_numbers"]
PER_STATUS = ["/plots/heading", "/plots/psi", "/plots/u", "/plots/speed/command", "/plots/flags/controller"]


def expected(n: int, rover: Rover = EX1) -> dict[str, int]:
    """Samples of ``viz_stream(n, rover=rover)`` drawn without decimation (one per message
    and entity; the forces once per tick, when every wheel has reported)."""
    per_tick = [*PER_STATUS, "/plots/cmd/command", "/plots/cmd/measured", "/plots/fx", "/plots/fy", "/plots/fz",
                "/panel/ft", "/panel/ft_numbers", *PER_TRUTH]
    return {e: n for e in per_tick}


def assert_draws_the_rover(rrd, rover: Rover) -> None:
    """The .rrd's wheels, chassis and wheel panel are the rover file's."""
    from services.viz import panel

    approx = lambda values: pytest.approx(values, abs=1e-6)  # noqa: E731  (float32 in the file)
    first = rows(rrd, "/world/rover/wheels")[0]  # nothing of them before the first truth
    assert "/world/rover/wheels" not in samples(rrd)[1]
    assert first["Cylinders3D:radii"] == approx([w.radius for w in rover.wheels])
    assert first["Cylinders3D:lengths"] == approx([w.width for w in rover.wheels])  # the first truth of sample_stream: sinkage 10 mm + 1 mm per wheel
    assert first["Cylinders3D:centers"] == [approx([w.x, w.y, w.radius - 0.01 - 0.001 * j])
                                            for j, w in enumerate(rover.wheels)]
    names = static_values(rrd, "/panel/names")  # the panel's rows: the left side front to rear, then the right
    order = sorted(names["Points2D:labels"], key=lambda n: names["Points2D:positions"][rover.names.index(n)][1])
    assert order == [rover.names[i] for i in panel.row_order(rover)]
    assert [rover.wheels[rover.names.index(n)].side for n in order] == sorted(w.side for w in rover.wheels)
    body = static_values(rrd, "/world/rover/body")
    (hx, hy, _), = body["Boxes3D:half_sizes"]
    assert hy <= min(abs(w.y) - w.width / 2 for w in rover.wheels) + 1e-6  # between the wheels
    assert hx < rover.body.length / 2 and body["Boxes3D:labels"] == [rover.name]
    for entity in ("/plots/cmd/command", "/plots/fx", "/plots/fy", "/plots/fz", "/plots/slip", "/plots/slip_angle",
                   "/plots/sinkage"):
        assert static_values(rrd, entity)["SeriesLines:names"] == list(rover.names)


def write_log(path, sent) -> None:
    with open(path, "wb") as f:
        w = LogWriter(f, KEYS)
        for i, (key, msg) in enumerate(sent):
            w.write(msgspec.msgpack.encode(msg), key, i)
        w.finish()


def test_view_decimates_per_stream_on_stamps(tmp_path):
    rec = rr.RecordingStream("rover-test", recording_id="decimate")
    rec.set_sinks(rr.FileSink(str(tmp_path / "d.rrd")))
    view = RerunView(rec, EX1, max_rate_hz=25.0)  # every other 20 ms tick
    for _, msg in sample_stream(10):
        view.log(msg)
    rec.flush()
    rec.disconnect()
    assert view.counts["plots/u"] == 5 and view.counts["plots/fx"] == 5
    assert view.counts["panel/ft"] == 5 == view.counts["plots/fz"]  # the four wheels' forces, together
    assert view.skipped == 5 * 7  # 7 drawable messages per tick (not the IMU), every other tick


def test_view_draws_a_message_that_does_not_fit_the_rover_nowhere_and_counts_it(tmp_path):
    rec = rr.RecordingStream("rover-test", recording_id="misfit")
    rec.set_sinks(rr.FileSink(str(tmp_path / "m.rrd")))
    heard = []
    view = RerunView(rec, EX1, on_reject=lambda code, reason: heard.append((code, reason)))
    drawn = [view.log(msg) for _, msg in sample_stream(2, rover=SIX)]
    rec.flush()
    rec.disconnect()
    # per tick: the Wrench of ml and mr, the six-wheel command and truth do not fit EX1
    assert view.rejected == {"unknown_wheel": 4, "wheel_count": 4}
    assert drawn.count(False) == 8 + 2  # and the IMU samples, which are not drawn
    assert ("wheel_count", "Truth has 6 wheels, rover EX1 has 4") in heard
    assert ("unknown_wheel", "Wrench of wheel 'ml': rover EX1 has fl, fr, rl, rr") in heard
    assert "plots/slip" not in view.counts
    assert view.counts["plots/fx"] == 2 and view.counts["plots/u"] == 2  # EX1's four wheels, once a tick


def test_ex1_is_drawn_at_its_track_not_at_the_body_corners(tmp_path):
    rrd, _ = record(tmp_path)
    centers = rows(rrd, "/world/rover/wheels")[0]["Cylinders3D:centers"]
    assert [round(c[1], 6) for c in centers] == [0.2, -0.2, 0.2, -0.2]  # ex1.toml's track 0.40 m
    assert_draws_the_rover(rrd, EX1)


@pytest.mark.parametrize("name", sorted(ROVERS))
def test_replay_into_rrd_holds_the_expected_entities_and_samples(tmp_path, name):
    rover_file, rover = ROVERS[name]
    log, rrd = tmp_path / "run.mcap", tmp_path / "new" / "dir" / "run.rrd"  # its directory is created
    n = 120  # more than one trajectory segment
    write_log(log, list(viz_stream(n, rover=rover)))
    argv = ["--rover", str(rover_file)] if rover is not EX1 else []  # EX1: the default
    result = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(log), "--rrd", str(rrd),
                             *argv], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "not drawn" not in result.stdout
    temporal, static, blueprints = samples(rrd)
    segments = {e: c for e, c in temporal.items() if e.startswith("/world/trajectory/s")}
    assert segments == {"/world/trajectory/s0": 1}  # 100 points closed, 20 open
    assert {e: c for e, c in temporal.items() if e not in segments} == expected(n, rover)
    assert {"/world/ground", "/world/reference", "/world/rover/body", "/world/rover/camera", "/world/overview"} <= static
    assert blueprints, "the default blueprint is in the file"
    assert_draws_the_rover(rrd, rover)


def test_replay_of_a_six_wheel_log_as_ex1_says_what_it_did_not_draw(tmp_path):
    log, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    write_log(log, list(sample_stream(10, rover=SIX)))
    result = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(log), "--rrd", str(rrd)],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert ("20 not drawn (unknown_wheel: not rover EX1's), 20 not drawn (wheel_count: not rover EX1's)"
            in result.stdout), result.stdout


@pytest.mark.parametrize("name", sorted(ROVERS))
def test_viz_streams_the_bus_to_grpc_and_rrd(tmp_path, procs, router, bus, name):
    rover_file, rover = ROVERS[name]
    rrd, port = tmp_path / "new" / "live.rrd", free_port()  # its directory is created
    n = 60
    argv = ["--rover", str(rover_file)] if rover is not EX1 else []  # EX1: the default
    faults: list[Fault] = []
    bus.subscribe(KEYS.fault("viz"), Fault, lambda m, k: faults.append(m))
    viz = procs.start("viz", "--rrd", str(rrd), "--port", str(port), "--max-rate", "0", "--mode", "lockstep",
                      "--connect", router, *argv)  # published as fast as it goes: a lockstep run, drawn whole
    wait_alive(bus, {"viz"})
    with socket.create_connection(("127.0.0.1", port), 2.0):  # the gRPC server is on loopback
        pass
    publish(bus, viz_stream(n, rover=rover))
    bus.publisher(KEYS.truth, reliable_block=True).put_raw(b"\xc1")  # rejected by the bus, not drawn
    other = EX1 if rover is SIX else SIX  # a truth and a command of another rover: counted, not drawn
    misfits = [m for _, m in sample_stream(1, rover=other) if isinstance(m, (Truth, WheelCommand))]
    publish(bus, [(KEYS.truth if isinstance(m, Truth) else KEYS.cmd_wheels, m) for m in misfits])
    time.sleep(1.0)
    assert procs.stop(viz, timeout=120) == 0, procs.output(viz)  # it draws its queue, then compacts
    out = procs.output(viz)
    assert f"rerun --connect rerun+http://127.0.0.1:{port}/proxy" in out
    assert "rejected 2;" in out, out
    assert {f.code for f in faults} >= {"wheel_count"}  # reported on the bus as well
    temporal, static, _ = samples(rrd)
    drawn = {e: c for e, c in temporal.items() if not e.startswith("/world/trajectory/s")}
    faults_drawn = {e: drawn.pop(e, 0) for e in ("/plots/flags/faults", "/faults")}
    assert drawn == expected(n, rover)
    assert faults_drawn["/faults"] >= 1 and faults_drawn["/faults"] == faults_drawn["/plots/flags/faults"]  # its own
    assert "lockstep run:" in out and "dropped 0:" in out
    assert "compacted" in out
    assert_draws_the_rover(rrd, rover)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the viewer's file, read while it writes
def test_viz_pushes_to_a_viewer_started_before_the_run(tmp_path, procs, router, bus):
    """Issue 27: a page opened before `rover up` never retried (viz's own gRPC server was not up
    yet). A viewer started first (here Rerun's own proxy, `rerun --serve-grpc`, the server that
    `rerun --serve-web` runs for its page) gets the run when viz pushes to it (`--viewer URL`,
    as `rover up --viewer` passes it): a viewer of that proxy (Rerun's CLI, saving what it gets)
    receives every status viz drew."""
    import os
    import signal

    env = {**os.environ, "RERUN_TELEMETRY": "0", "TELEMETRY_ENABLED": "false"}
    proxy_port = free_port()
    url = f"rerun+http://127.0.0.1:{proxy_port}/proxy"
    rerun_cli = [sys.executable, "-m", "rerun", "--bind", "127.0.0.1"]
    servers = [subprocess.Popen([*rerun_cli, "--serve-grpc", "--port", str(proxy_port)], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        while not accepts(proxy_port):
            assert servers[0].poll() is None, "rerun --serve-grpc ended"
            time.sleep(0.1)
        n = 40
        viz = procs.start("viz", "--viewer", url, "--max-rate", "0", "--mode", "lockstep", "--connect", router)
        wait_alive(bus, {"viz"})
        publish(bus, viz_stream(n))
        time.sleep(1.0)
        assert procs.stop(viz, timeout=120) == 0, procs.output(viz)
        assert f"the viewer at {url}" in procs.output(viz)
        got = tmp_path / "got.rrd"  # a viewer connecting now: the proxy keeps the run for it
        servers.append(subprocess.Popen([*rerun_cli, "--port", str(free_port()), url, "--save", str(got)], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        heading: list = []
        while len(heading) < n and servers[1].poll() is None:  # until it has all (or the test's timeout)
            time.sleep(0.5)
            try:
                heading = rows(got, "/plots/heading")
            except Exception:  # not written yet, or mid-chunk
                pass
        assert sorted(round(r["sim_time"] * 1e9) for r in heading) == sorted(
            m.stamp_ns for _, m in viz_stream(n) if isinstance(m, ControllerStatus))
    finally:
        for server in servers:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_rover_up_gives_viz_the_plants_mode(mode):
    """The viewer's policy follows the plant's mode (a lockstep run is never thinned), never the
    pace of the data: `rover up` gives viz the mode it starts the plant in."""
    from services.up import service_commands

    commands = service_commands("tcp/127.0.0.1:1", "scenarios/paper.toml", mode, "decel", None, 0, "r.mcap",
                                "r.rrd", 0)
    for name in ("plant", "viz"):
        argv = commands[name]
        assert argv[argv.index("--mode") + 1] == mode, name
    pushed = service_commands("tcp/127.0.0.1:1", "scenarios/paper.toml", mode, "decel", None, 0, "r.mcap", "r.rrd",
                              9876, viewer="rerun+http://127.0.0.1:9/proxy")["viz"]  # rover up --viewer
    assert pushed[pushed.index("--viewer") + 1] == "rerun+http://127.0.0.1:9/proxy" and "--port" not in pushed


def test_viz_exits_naming_the_port_when_the_grpc_port_is_taken(tmp_path, router):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "services.cli", "viz", "--port", str(port),
                                 "--rrd", str(tmp_path / "x.rrd"), "--connect", router],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    assert result.stderr.strip().splitlines() == [
        f"viz: cannot serve the Rerun gRPC stream on 127.0.0.1:{port}: Address already in use"]
    assert "watch live" not in result.stdout


# -- what a researcher reads off the view ----------------------------------------------------

def test_the_blueprint_follows_the_rover_shows_the_whole_path_and_collapses_the_panels(tmp_path):
    from services.viz import view as v

    rrd, _ = record(tmp_path)
    bp = blueprint_of(rrd)
    assert bp["/time_panel"]["TimePanelBlueprint:state"] == [2]  # collapsed: the play bar only
    assert bp["/time_panel"]["TimePanelBlueprint:timeline"] == ["sim_time"]
    assert bp["/blueprint_panel"]["PanelBlueprint:state"] == [1] == bp["/selection_panel"]["PanelBlueprint:state"]
    views = bp["views"]
    spatial = {name: view for name, view in views.items() if view["class"] == "3D"}
    follow = next(view for name, view in spatial.items() if "followed" in name)
    whole = next(view for name, view in spatial.items() if "whole path" in name)
    assert next(name for name in spatial if "followed" in name).startswith("EX1, followed")
    # the follow view looks through a camera riding on the rover; the overview through one over the ground
    assert follow["EyeControls3D"]["EyeControls3D:tracking_entity"] == ["world/rover/camera"]
    assert whole["EyeControls3D"]["EyeControls3D:tracking_entity"] == ["world/overview"]
    assert "- world/rover/wheels" in whole["ViewContents"]["ViewContents:query"]
    assert follow["defaults"]["LineStrips3D:radii"] == [pytest.approx(v.LINE_RADIUS)]
    assert whole["defaults"]["LineStrips3D:radii"][0] < 0  # screen points: visible from far above
    panel = next(view for view in views.values() if view["class"] == "2D")
    assert panel["origin"] == "panel"
    assert any(view["class"] == "TextLog" and view["origin"] == "faults" for view in views.values())
    plots = {view["origin"]: view for view in views.values() if view["class"] == "TimeSeries"}
    assert set(plots) == set(v.SERIES)
    for origin, plot in plots.items():
        legend = plot["PlotLegend"]
        assert legend["PlotLegend:corner"] == [2]  # right top, in the room past the cursor ...
        assert plot["TimeAxis"]["TimeAxis:view_range"] == [{"start": None, "end": int(v.TIME_MARGIN_S * 1e9)}]
        single = origin in ("plots/u", "plots/lateral", "plots/flags")
        assert legend["PlotLegend:visible"] == [not single], origin  # ... none on a line or on the lanes
    assert [name for name, view in views.items() if view["origin"] == "plots/heading"] == [v.SERIES["plots/heading"]]
    assert "guidance" in v.SERIES["plots/heading"]  # why it differs from the summary's on a curved path
    assert [name for name, view in views.items() if view["origin"] == "plots/sinkage"] == ["sinkage [mm]"]


@pytest.mark.parametrize("name, start_error_deg", [("paper", 0.0), ("heading-error", 20.0)])
def test_the_heading_plot_shows_the_deadband_inside_its_range_and_the_start_error(tmp_path, name, start_error_deg):
    """Issue 27: with an automatic y range the +-theta_db lines were the heading plot's edges. The
    blueprint of `rover replay --rrd --scenario` fixes the range: the deadband (the controller
    file's theta_db) a third of the way in, and the scenario's start heading error inside it."""
    import math
    import tomllib

    theta_db = math.degrees(tomllib.loads((CONFIG_DIR / "controller.toml").read_text())["controller"]["theta_db"])
    log, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    write_log(log, list(viz_stream(3)))
    result = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(log), "--rrd", str(rrd),
                             "--scenario", f"scenarios/{name}.toml"], cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    heading = next(view for view in blueprint_of(rrd)["views"].values() if view["origin"] == "plots/heading")
    (lo, hi), = heading["ScalarAxis"]["ScalarAxis:range"]
    assert lo == -hi
    assert hi >= 3 * theta_db - 1e-9  # +-theta_db well inside, not on the edges
    assert hi > start_error_deg + theta_db - 1e-9  # the start's error is drawn, not clipped
    drawn = rows(rrd, "/plots/heading")
    assert drawn and all(lo < v < hi for r in drawn for v in r["Scalars:scalars"][:2])  # theta, theta'


def test_the_follow_camera_rides_behind_and_above_the_rover_looking_at_it(tmp_path):
    import numpy as np

    for rover in (EX1, SIX):
        rrd, _ = record(tmp_path, rover, name=rover.name)
        camera = static_values(rrd, "/world/rover/camera")
        position = np.array(camera["Transform3D:translation"][0])
        forward = np.array(camera["Transform3D:mat3x3"][0]).reshape(3, 3, order="F")[:, 2]  # RDF: z forward
        assert position[0] < -rover.body.length and position[2] > rover.body.length  # behind, above
        to_rover = -position / np.linalg.norm(position)  # towards the body frame's origin
        assert forward @ to_rover > 0.99  # it looks at the rover
        down = np.degrees(np.arcsin(-forward[2]))
        assert 20 < down < 45, down
        assert camera["Pinhole:line_width"] == [0.0]  # its frustum is not drawn


def test_units_match_the_summary_heading_in_degrees_sinkage_in_millimetres(tmp_path):
    import math

    from services.controller.node import config_for

    rrd, _ = record(tmp_path, n=30)
    heading = [r["Scalars:scalars"] for r in rows(rrd, "/plots/heading")]  # theta, theta', +-theta_db
    assert [h[0] for h in heading] == pytest.approx([math.degrees(-0.002 * i) for i in range(30)], rel=1e-5)
    db = math.degrees(config_for().theta_db)
    assert heading[25] == pytest.approx([math.degrees(-0.05)] * 2 + [db, -db], rel=1e-5)  # past the deadband
    assert heading[0][1:] == pytest.approx([0.0, db, -db], abs=1e-9)
    psi = rows(rrd, "/plots/psi")[10]["Scalars:scalars"]
    assert psi == pytest.approx([math.degrees(-0.02), 0.0], abs=1e-6)
    sinkage = rows(rrd, "/plots/sinkage")[0]["Scalars:scalars"]
    assert sinkage == pytest.approx([10.0, 11.0, 12.0, 13.0], rel=1e-5)  # 10 mm + 1 mm per wheel
    assert rows(rrd, "/plots/slip")[0]["Scalars:scalars"] == pytest.approx([0.1, 0.2, 0.3, 0.4], rel=1e-5)
    assert rows(rrd, "/plots/lateral/y")[3]["Scalars:scalars"] == pytest.approx([-0.01 * 3 * 0.02], rel=1e-5)


@pytest.mark.parametrize("name", sorted(ROVERS))
def test_every_wheel_has_its_own_colour_left_cool_right_warm(tmp_path, name):
    import colorsys

    rover = ROVERS[name][1]
    rrd, _ = record(tmp_path, rover)
    series = static_values(rrd, "/plots/cmd/command")
    colors = [tuple(int(c) >> s & 255 for s in (24, 16, 8)) for c in series["SeriesLines:colors"]]
    assert len(set(colors)) == rover.count  # no two wheels alike, in any plot
    for entity in ("/plots/fx", "/plots/fy", "/plots/fz", "/plots/slip", "/plots/slip_angle", "/plots/sinkage"):
        assert static_values(rrd, entity)["SeriesLines:colors"] == series["SeriesLines:colors"]  # everywhere
    assert static_values(rrd, "/plots/cmd/measured")["SeriesPoints:colors"] == series["SeriesLines:colors"]
    for w, rgb in zip(rover.wheels, colors):
        hue = colorsys.rgb_to_hsv(*(c / 255 for c in rgb))[0] * 360
        cool = 90 <= hue <= 300
        assert cool == (w.side == "left"), (w.name, rgb, hue)
    widths = series["SeriesLines:widths"]  # the front wheel of a side is drawn widest (both lines show)
    for side in ("left", "right"):
        idx = sorted(rover.indices(side), key=lambda i: -rover.wheels[i].x)
        assert [widths[i] for i in idx] == sorted((widths[i] for i in idx), reverse=True)
        assert widths[idx[0]] > widths[idx[-1]]
    grousers = rows(rrd, "/world/rover/grousers")[0]["LineStrips3D:colors"]  # grousers in the wheel's colour
    per_wheel = [series["SeriesLines:colors"][i] for i, w in enumerate(rover.wheels) for _ in range(w.grouser_count)]
    assert grousers == per_wheel


def test_wheels_sink_to_their_sinkage_and_are_coloured_by_slip(tmp_path):
    from services.viz.panel import SLIP_RANGE, slip_color

    rrd, _ = record(tmp_path)
    first = rows(rrd, "/world/rover/wheels")[0]
    for (x, y, z), w, j in zip(first["Cylinders3D:centers"], EX1.wheels, range(4)):
        assert z == pytest.approx(w.radius - (0.01 + 0.001 * j), abs=1e-6)  # the rim 10-13 mm into the ground
    colors = [tuple(int(c) >> s & 255 for s in (24, 16, 8)) for c in first["Cylinders3D:colors"]]
    assert colors == [slip_color(0.1 * (j + 1)) for j in range(4)]
    assert slip_color(0.0) == (225, 225, 225)
    red, blue = slip_color(SLIP_RANGE), slip_color(-SLIP_RANGE)
    assert red[0] > 150 > red[2] and blue[2] > 150 > blue[0]
    assert slip_color(0.9) == red  # saturated past the colour bar's end
    faint = slip_color(0.05)  # the paper's small slips tint clearly: a quarter of the range is a third of the way
    assert 225 - faint[2] > (225 - red[2]) / 3
    grousers = rows(rrd, "/world/rover/grousers")
    strips = grousers[0]["LineStrips3D:strips"]
    assert len(strips) == sum(w.grouser_count for w in EX1.wheels)
    tip = strips[0][1]  # fl's first grouser tip: grouser_height beyond the rim
    assert math_dist(tip, (EX1.wheels[0].x, EX1.wheels[0].y - 0.06, first["Cylinders3D:centers"][0][2])) == \
        pytest.approx(EX1.wheels[0].radius + EX1.wheels[0].grouser_height, abs=1e-5)
    assert grousers[1]["LineStrips3D:strips"][0] != strips[0]  # they turn with omega


def math_dist(a, b) -> float:
    return sum((p - q) ** 2 for p, q in zip(a, b)) ** 0.5


@pytest.mark.parametrize("name", sorted(ROVERS))
def test_the_wheel_panel_draws_each_force_at_one_scale_for_left_and_right(tmp_path, name):
    """The panel is orthographic: a bar from each column's zero, the same length for the same
    force on either side; the numbers beside; sinkage and slip in their paper ranges."""
    from services.viz import panel

    rover = ROVERS[name][1]
    rrd, _ = record(tmp_path, rover, name=name)
    columns = {c.key: c for c in panel.columns(rover)}
    ft = rows(rrd, "/panel/ft")[0]
    n = rover.count
    bars, labels = ft["LineStrips2D:strips"], rows(rrd, "/panel/ft_numbers")[0]["Points2D:labels"]
    rows_y = panel.row_y(rover)
    for j in range(n):  # sample_stream: Fx 7.5 - 3 j N, Fz 58 + j N
        (x0, y0), (x1, y1) = bars[j]
        scale = panel.COLUMN_WIDTH / (columns["fx"].hi - columns["fx"].lo)  # one scale: panel units per newton
        assert y0 == y1 == pytest.approx(rows_y[j]) and x0 == pytest.approx(columns["fx"].zero)
        assert x1 - x0 == pytest.approx((7.5 - 3 * j) * scale, abs=1e-4)
        assert labels[j] == f"{7.5 - 3 * j:+.1f} N" and labels[n + j] == f"{58 + j:.0f} N"
        (z0, _), (z1, _) = bars[n + j]
        assert z1 - z0 == pytest.approx((58 + j) * panel.COLUMN_WIDTH / columns["fz"].hi, abs=1e-4)
    assert len(set(rows_y)) == n and min(abs(a - b) for a in rows_y for b in rows_y if a != b) >= 1.0  # no overlap
    fx_range, fz_range = panel.ranges(rover)
    load = rover.body.mass * 9.81 / n
    assert 1.5 * load <= fz_range <= 3 * load and fx_range >= 0.3 * load  # the run's forces fill, not overflow
    wheels = rows(rrd, "/panel/wheels")[0]
    (s0, _), (s1, _) = wheels["LineStrips2D:strips"][0]  # fl's sinkage, 10 mm of a 30 mm column
    assert (s1 - s0) / panel.COLUMN_WIDTH == pytest.approx(10.0 / panel.SINKAGE_RANGE_MM, abs=1e-4)
    numbers = rows(rrd, "/panel/wheel_numbers")[0]["Points2D:labels"]
    assert numbers[0] == "10.0 mm" and numbers[n] == "+0.100"
    bar = static_values(rrd, "/panel/slip_colour_bar")  # the colour bar of the wheels' slip colours
    assert len(bar["LineStrips2D:strips"]) == 20 and len(set(bar["LineStrips2D:colors"])) == 20
    ticks = static_values(rrd, "/panel/tick_labels")["Points2D:labels"]
    assert {"-0.2", "0", "0.2", "30"} <= set(ticks)


@pytest.mark.parametrize("name", sorted(ROVERS))
def test_the_wheel_panels_labels_stand_clear_of_its_bars(tmp_path, name):
    """Issue 27: on the six-wheel rover the panel's labels covered its bars (the column titles
    over the first row, Fx's tick numbers touching, the slip ticks over the colour bar). Measured
    on the screenshot (1920 x 1080, six wheels): a row is 20.5 px, a label about 20 px high and
    drawn about 12 px (0.6 row) below its point; "+19.9 N" is about 50 px wide (1.2 rows each
    side). Everything stands inside the panel's fixed bounds."""
    from services.viz import panel

    drop, half_high, half_wide = 0.6, 0.45, 1.2  # [rows]
    rover = ROVERS[name][1]
    rrd, _ = record(tmp_path, rover, name=name)
    strips = rows(rrd, "/panel/ft")[0]["LineStrips2D:strips"] + rows(rrd, "/panel/wheels")[0]["LineStrips2D:strips"]
    top = min(y for strip in strips for _, y in strip) - panel.BAR_HALF
    bottom = max(y for strip in strips for _, y in strip) + panel.BAR_HALF
    titles = static_values(rrd, "/panel/titles")["Points2D:positions"]
    ticks = static_values(rrd, "/panel/tick_labels")["Points2D:positions"]
    colour = [y for strip in static_values(rrd, "/panel/slip_colour_bar")["LineStrips2D:strips"] for _, y in strip]
    assert all(y + drop + half_high < top for _, y in titles)
    assert all(y + drop - half_high > bottom for _, y in ticks)
    assert min(colour) - 0.2 > max(y for _, y in ticks) + drop + half_high  # the colour bar's radius 0.2
    row_px, char_px, pad_px = 20.5, 8.0, 10.0  # a row, a character of a number, a label box's margins
    for c in panel.columns(rover):
        ticks_ = sorted(c.ticks)
        for a, b in zip(ticks_, ticks_[1:]):  # neighbouring tick numbers do not touch
            width = ((len(f"{a:g}") + len(f"{b:g}")) / 2 * char_px + pad_px) / row_px
            assert c.x(b) - c.x(a) > width, (c.key, a, b)
        number_x, _ = panel.number_at(c, 0.0)
        assert number_x - half_wide > c.x(c.hi) + panel.BAR_HALF  # clear of a full bar's round end
    view = next(view for view in blueprint_of(rrd)["views"].values() if view["origin"] == "panel")
    (bounds,) = view["VisualBounds2D"]["VisualBounds2D:range"]
    y0, y1 = bounds["y_range"]
    assert y0 < min(y for _, y in titles) and max(colour) + 0.2 < y1


def test_discrete_signals_draw_every_control_step_as_steps(tmp_path):
    """Issue 27: theta', u and the commands take two values; averaged over a pixel they drew
    a plateau halfway. Every series is drawn point by point (no aggregation), those of the
    control step held until the next tick."""
    from services.viz.view import STEPPED

    rrd, _ = record(tmp_path)
    series = [e for e in samples(rrd)[1] if e.startswith("/plots/")]
    assert len(series) >= 14
    for entity in series:
        style = static_values(rrd, entity)
        kind = "SeriesLines" if f"SeriesLines:names" in style else "SeriesPoints"
        if kind == "SeriesLines":
            assert style["SeriesLines:aggregation_policy"] == [1], entity  # Off: every point drawn
            stepped = entity.removeprefix("/") in STEPPED
            assert style["SeriesLines:interpolation_mode"] == [2 if stepped else 1], entity  # StepAfter / Linear
    assert {"/plots/heading", "/plots/u", "/plots/cmd/command", "/plots/speed/command"} <= {
        "/" + e for e in STEPPED}


def test_the_view_draws_what_the_controller_and_the_motors_did(tmp_path):
    """The measured rim speed beside each command, the rover's speed against v_ref and the side
    commands, the floor and ceiling flags as lanes, Fy and the slip angle."""
    import math

    from services.controller.node import config_for
    from services.viz.view import FLAG_HIGH, FLAG_LANES

    rrd, _ = record(tmp_path, n=60)
    measured = rows(rrd, "/plots/cmd/measured")
    command = rows(rrd, "/plots/cmd/command")
    assert measured[0]["Scalars:scalars"] == pytest.approx([0.9 * v for v in command[0]["Scalars:scalars"]], rel=1e-5)
    speed = rows(rrd, "/plots/speed/command")
    assert [r["Scalars:scalars"][0] for r in speed] == pytest.approx([config_for().v_ref] * 60)  # v_ref
    assert rows(rrd, "/plots/speed/rover")[0]["Scalars:scalars"] == pytest.approx([0.5])  # truth's vx
    flags = [r["Scalars:scalars"] for r in rows(rrd, "/plots/flags/controller")]  # top to bottom
    lanes = list(reversed(FLAG_LANES))
    floor_l, floor_r = lanes.index("floor L"), lanes.index("floor R")
    assert flags[0] == pytest.approx([len(FLAG_LANES) - 1 - k for k in range(len(FLAG_LANES))])  # nothing set
    # sample_stream: theta past the deadband from tick 21, the left side slowed to its floor from tick 50
    assert flags[-1][floor_l] == pytest.approx(len(FLAG_LANES) - 1 - floor_l + FLAG_HIGH)
    assert flags[-1][floor_r] == pytest.approx(len(FLAG_LANES) - 1 - floor_r)
    assert rows(rrd, "/plots/fy")[0]["Scalars:scalars"] == pytest.approx([0.1] * 4, abs=1e-6)
    assert rows(rrd, "/plots/slip_angle")[0]["Scalars:scalars"] == pytest.approx([math.degrees(0.0)] * 4)


def test_a_fault_is_drawn_on_its_lane_at_the_sim_time_it_came_and_written_out(tmp_path):
    from services.viz.view import FAULT_LANE

    fault = Fault(stamp_ns=1_798_000_000_000_000_000, seq=0, service="plant", code="overrun",
                  reason="realtime plant 30 ms behind the wall clock", key="", count=3)
    rrd, view = record(tmp_path, n=5, extra=[fault])
    (point,) = rows(rrd, "/plots/flags/faults")
    assert point["sim_time"] == pytest.approx(0.08)  # the last tick drawn, not the wall-clock stamp
    assert point["Scalars:scalars"][0] > FAULT_LANE
    (text,) = rows(rrd, "/faults")
    assert text["TextLog:text"] == ["plant overrun: realtime plant 30 ms behind the wall clock (count 3)"]
    assert view.faults == 1


def test_lines_lie_above_the_ground_and_the_reference_is_labelled_at_its_start(tmp_path):
    from services.viz.view import LINE_LIFT, LINE_RADIUS

    rrd, _ = record(tmp_path)
    ground = static_values(rrd, "/world/ground")
    (gx, _, gz), = ground["Boxes3D:centers"]
    (sx, _, sz), = ground["Boxes3D:half_sizes"]
    assert gz + sz == pytest.approx(0.0, abs=1e-6)  # the ground's top is z = 0
    reference = static_values(rrd, "/world/reference")
    strips = reference["LineStrips3D:strips"]
    assert all(p[2] >= LINE_RADIUS + LINE_LIFT - 1e-6 for strip in strips for p in strip)
    assert reference["LineStrips3D:labels"][0] == "reference Y = 0" and not any(reference["LineStrips3D:labels"][1:])
    assert strips[0][0][0] == pytest.approx(gx - sx, abs=1e-5)  # the labelled strip is the start
    trajectory = rows(rrd, "/world/trajectory/open")[-1]["LineStrips3D:strips"][0]
    assert all(p[2] >= LINE_RADIUS + LINE_LIFT - 1e-6 for p in trajectory)
    assert "LineStrips3D:radii" not in reference  # each view gives its own (metres close up, points from above)
    grid = static_values(rrd, "/world/grid")["LineStrips3D:strips"]  # a line every metre on the ground
    xs = sorted({round(line[0][0], 6) for line in grid if line[0][0] == line[-1][0]})
    assert xs and all(b - a == pytest.approx(1.0) for a, b in zip(xs, xs[1:]))


def _in_overview(rrd, points) -> bool:
    """Whether every (x, y) lies within the overview camera's view of the ground."""
    import math

    from services.viz.view import OVERVIEW_ASPECT

    camera = static_values(rrd, "/world/overview")
    cx, cy, height = camera["Transform3D:translation"][0]
    fov = 2 * math.atan(camera["Pinhole:resolution"][0][1] / 2 / camera["Pinhole:image_from_camera"][0][4])
    half_y = height * math.tan(fov / 2)
    half_x = half_y * OVERVIEW_ASPECT
    return all(abs(x - cx) <= half_x and abs(y - cy) <= half_y for x, y in points)


@pytest.mark.parametrize("name", ["s-curve", "cross-slope", "paper"])
def test_the_ground_and_the_overview_are_sized_to_the_path(tmp_path, name):
    """Issue 27: the s-curve left its 4 m strip and the overview; the ground now covers the
    scenario's path (and the distance to drive) from the start, and the overview sees all of it."""
    from services.plant.scenario import load_scenario
    from services.controller.guidance import Path as GuidancePath

    scenario = load_scenario(f"scenarios/{name}.toml")
    rrd, _ = record(tmp_path, scenario=scenario, name=name)
    path = (GuidancePath.from_spec(scenario.path).vertices if scenario.path.given
            else [(0.0, 0.0), (scenario.distance_m, 0.0)])
    if scenario.terrain.flat:
        ground = static_values(rrd, "/world/ground")
        (gx, gy, _), = ground["Boxes3D:centers"]
        (sx, sy, _), = ground["Boxes3D:half_sizes"]
        assert all(abs(x - gx) < sx and abs(y - gy) < sy for x, y in path)
    else:
        vertices = static_values(rrd, "/world/ground")["Mesh3D:vertex_positions"]
        xs, ys = [v[0] for v in vertices], [v[1] for v in vertices]
        assert all(min(xs) < x < max(xs) and min(ys) < y < max(ys) for x, y in path)
    assert _in_overview(rrd, path)


def test_a_cross_slope_is_drawn_tilted_with_the_rover_on_it(tmp_path):
    """The cross-slope rises to the left by 15 deg: the ground mesh and the rover's frame tilt
    with it (the plant moves the rover in the slope's tangent plane)."""
    import math

    import numpy as np

    from services.plant.scenario import load_scenario

    scenario = load_scenario("scenarios/cross-slope.toml")
    rrd, _ = record(tmp_path, scenario=scenario, name="slope")
    vertices = np.array(static_values(rrd, "/world/ground")["Mesh3D:vertex_positions"])
    rise = np.polyfit(vertices[:, 1], vertices[:, 2], 1)[0]
    assert rise == pytest.approx(math.tan(math.radians(15.0)), rel=1e-3)
    pose = rows(rrd, "/world/rover")[-1]
    rotation = np.array(pose["Transform3D:mat3x3"]).reshape(3, 3, order="F")
    normal = rotation[:, 2]
    assert math.degrees(math.acos(normal[2])) == pytest.approx(15.0, abs=0.01) and normal[1] < 0  # leans uphill-left
    (x, y, z), = pose["Transform3D:translation"]
    assert z == pytest.approx(y * math.tan(math.radians(15.0)), abs=1e-4)  # on the slope's surface
    labels = static_values(rrd, "/world/terrain/contour_labels")["Points3D:labels"]
    assert len(labels) == len(set(labels))  # one label per labelled height, not stacked


# -- the live feed keeps the view current ------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_feed_draws_the_newest_and_skips_what_waited_too_long():
    from services.viz.feed import LiveFeed

    clock, drawn, reports = FakeClock(), [], []
    feed = LiveFeed(drawn.append, capacity=100, max_lag_s=1.0, clock=clock, realtime=True,
                    on_drops=lambda stale, overflow, final: reports.append((stale, overflow, final)))
    for i in range(10):  # the drawing thread stalls while ten messages come in over 1.8 s
        feed.put(i)
        clock.t += 0.2
    feed.drain()
    assert drawn == [5, 6, 7, 8, 9]  # those older than 1 s are not drawn: the view jumps to the present
    assert feed.stale == 5 and feed.overflow == 0 and feed.max_wait_s == pytest.approx(1.0)
    feed.report(True)
    assert reports[-1] == (5, 0, True)


def test_feed_full_drops_its_oldest_never_the_newest():  # in a realtime run
    from services.viz.feed import LiveFeed

    drawn = []
    feed = LiveFeed(drawn.append, capacity=3, max_lag_s=0.0, clock=FakeClock(), realtime=True)
    for i in range(8):
        feed.put(i)
    feed.drain()
    assert drawn == [5, 6, 7] and feed.overflow == 5 and feed.stale == 0 and feed.received == 8


def test_feed_with_no_lag_bound_draws_everything_in_order():
    from services.viz.feed import LiveFeed

    clock, drawn = FakeClock(), []
    feed = LiveFeed(drawn.append, capacity=100, max_lag_s=0.0, clock=clock)
    for i in range(5):
        feed.put(i)
        clock.t += 10.0
    feed.stop()  # never started: drains here
    assert drawn == [0, 1, 2, 3, 4] and feed.dropped == 0


def test_a_silent_wheel_sensor_does_not_hold_the_others_back(tmp_path):
    """F/T samples are drawn together once every wheel has reported; a wheel silent for longer
    than FT_SILENCE_NS is no longer waited for: the others go on, its series has a gap (NaN)."""
    import math

    from schemas.messages import Wrench
    from services.viz.view import FT_SILENCE_NS

    rec = rr.RecordingStream("rover-test", recording_id="silent")
    rrd = tmp_path / "s.rrd"
    rec.set_sinks(rr.FileSink(str(rrd)))
    view = RerunView(rec, EX1)
    dt = 20_000_000
    for i in range(40):  # rr's sensor dies after the first tick
        for wheel in EX1.names if i == 0 else EX1.names[:3]:
            view.log(Wrench(stamp_ns=i * dt, seq=i, wheel=wheel, fx=1.0, fy=0.0, fz=50.0, tx=0.0, ty=0.0, tz=0.0))
    rec.flush()
    rec.disconnect()
    drawn = rows(rrd, "/plots/fx")
    assert drawn[0]["Scalars:scalars"] == [1.0] * 4
    waited = FT_SILENCE_NS // dt  # ticks held back while rr might still report
    assert [round(r["sim_time"] / 0.02) for r in drawn] == [0, *range(waited + 1, 40)]
    later = drawn[1]["Scalars:scalars"]
    assert later[:3] == [1.0] * 3 and math.isnan(later[3])


def test_feed_never_thins_a_lockstep_run_whatever_the_load():
    """Issue 27: the feed took "real time" from the data's pace (at most 2x) and dropped 92-93 %
    of lockstep runs that a loaded machine slowed to 1.4-1.9x. The mode is now the plant's: a
    lockstep run (or one not known yet) is drawn whole however long the drawing thread stalls
    and however full its queue; the same stall in a realtime run drops, and counts, the stale
    and the overflow."""
    from services.viz.feed import LiveFeed

    def run(realtime: bool) -> LiveFeed:
        clock, drawn = FakeClock(), []
        feed = LiveFeed(drawn.append, capacity=100, max_lag_s=1.0, clock=clock, realtime=realtime)
        for i in range(400):  # 4 s of wall time at 1.5 times real time, the drawing thread stalled
            feed.put(i)
            clock.t += 0.01
        feed.drain()
        assert drawn == sorted(drawn)
        return feed

    lockstep = run(False)
    assert lockstep.handled == 400 and lockstep.dropped == 0 and lockstep.max_backlog == 400
    realtime = run(True)
    assert realtime.overflow == 300 and realtime.stale == 0 and realtime.handled == 100  # the newest 100
    realtime = LiveFeed(lambda item: None, capacity=1000, max_lag_s=1.0, clock=(clock := FakeClock()), realtime=True)
    for i in range(400):
        realtime.put(i)
        clock.t += 0.01
    realtime.drain()
    assert realtime.stale == 300 and realtime.handled == 100  # all but the last second's


# -- a lockstep recording is complete whatever the machine's load ----------------------------

@pytest.mark.timeout(900)  # a whole run beside two busy processes
def test_a_lockstep_runs_rrd_holds_every_controller_status_of_its_log_on_a_loaded_machine(tmp_path):
    """Issue 27: under load lockstep runs slowed to 1.4-1.9 times real time and the viewer, which
    took "real time" from the data's pace, dropped 92-93 % of their messages. With two busy
    processes on the machine's cores throughout, `rover up --mode lockstep`'s run.rrd (read by
    Rerun's own reader) holds a heading row at the stamp of every ControllerStatus of its MCAP
    log (read by the mcap package), and viz says it ran lockstep, dropped nothing and compacted."""
    import json
    import os

    from mcap.reader import make_reader

    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        env = {**os.environ, "TELEMETRY_ENABLED": "false", "RERUN_TELEMETRY": "0"}
        result = subprocess.run([sys.executable, "-m", "services.cli", "up", "--mode", "lockstep", "--grpc-port", "0",
                                 "--distance", "2", "--run-name", "loaded"], cwd=tmp_path, capture_output=True,
                                text=True, timeout=600, env=env)
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    assert result.returncode == 0, result.stdout + result.stderr
    run = tmp_path / "runs" / "loaded"
    with open(run / "run.mcap", "rb") as f:
        logged = sorted(json.loads(message.data)["stamp_ns"] for _, channel, message in make_reader(f).iter_messages()
                        if channel.topic == KEYS.controller_status)
    assert len(logged) > 100
    drawn = sorted(round(r["sim_time"] * 1e9) for r in rows(run / "run.rrd", "/plots/heading"))
    assert drawn == logged
    viz = (run / "viz.log").read_text()
    assert "viz: lockstep run:" in viz and "dropped 0:" in viz and "compacted" in viz, viz
