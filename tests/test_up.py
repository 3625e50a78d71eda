"""`rover up`: it stops every service at Ctrl-C, and fails naming the service that died."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.up import START_ORDER, ServiceDied, Stack
from tests.conftest import free_port, wait_until


def _argv(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _processes(*words: str) -> list[int]:
    """Pids of the processes (not this one) whose command line mentions every one of ``words``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            cmdline = " ".join(_argv(int(entry.name)))
            if all(word in cmdline for word in words):
                pids.append(int(entry.name))
    return pids


class RoverUp:
    """`rover up` in realtime (a run of about 20 s) with its router on a known port."""

    def __init__(self, tmp_path: Path, *options: str):
        self.runs = tmp_path / "runs"
        self.run_dir = self.runs / "t"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "up", "--mode", "realtime", "--runs-dir", str(self.runs),
             "--run-name", "t", "--port", self.endpoint.rsplit(":", 1)[1], *options],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait_plant_running(self, timeout: float = 30.0) -> None:
        log = self.run_dir / "plant.log"  # the plant prints its first line once the others are alive
        if not wait_until(lambda: log.exists() and "plant realtime:" in log.read_text(), timeout, 0.05):
            self.proc.kill()
            out, err = self.proc.communicate()
            pytest.fail(f"the plant did not start:\n{out}{err}")

    def finish(self, timeout: float = 15.0) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err

    def left_behind(self) -> list[int]:
        return _processes(str(self.runs)) + _processes("services.cli", self.endpoint)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        for pid in self.left_behind():  # only ever our own children, by their run's endpoint/dir
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


@pytest.fixture
def rover_up(tmp_path):
    started: list[RoverUp] = []

    def start(*options: str) -> RoverUp:
        started.append(RoverUp(tmp_path, *options))
        return started[-1]

    yield start
    for up in started:
        up.close()


def test_ctrl_c_stops_every_service_and_exits_130(rover_up):
    up = rover_up("--no-viz")
    up.wait_plant_running()
    assert {"router.log", "logger.log", "sensors.log", "controller.log"} <= {
        p.name for p in up.run_dir.iterdir()}
    up.proc.send_signal(signal.SIGINT)
    code, out, err = up.finish()
    assert code == 130, out + err
    assert "rover up: service" not in err, err
    recorded = re.search(r"^logger: (\d+) messages recorded, (\d+) dropped, (\d+) lost on the way", out, re.M)
    assert recorded and int(recorded[1]) > 0 and recorded[2] == "0", out  # the logger's count
    assert wait_until(lambda: not up.left_behind(), timeout=5), up.left_behind()


def test_a_killed_service_fails_rover_up_naming_it(rover_up):
    up = rover_up("--no-viz")
    up.wait_plant_running()
    controller = [pid for pid in _processes("services.cli", up.endpoint) if "controller" in _argv(pid)]
    assert len(controller) == 1, controller
    os.kill(controller[0], signal.SIGKILL)
    code, out, err = up.finish()
    assert code == 1, out + err
    assert "rover up: service controller exited with code -9" in err
    assert "FAILED (controller" in err
    assert wait_until(lambda: not up.left_behind(), timeout=5), up.left_behind()


def test_a_logger_killed_mid_run_leaves_a_log_the_summary_calls_truncated(rover_up):
    up = rover_up("--no-viz")
    up.wait_plant_running()
    time.sleep(1.0)  # some of the run in the log
    logger = [pid for pid in _processes("services.cli", up.endpoint) if "logger" in _argv(pid)]
    os.kill(logger[0], signal.SIGKILL)
    code, out, err = up.finish()
    assert code == 1 and "service logger exited with code -9" in err, out + err
    mcap = up.run_dir / "run.mcap"
    assert f"log: {mcap} is truncated" in out and f"rover log recover {mcap}" in out, out


def test_a_taken_live_viewer_port_is_refused_before_anything_starts(rover_up):
    with socket.socket() as holder:  # the Rerun gRPC port is taken (an open viewer, another stack)
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        up = rover_up("--grpc-port", str(port))
        code, out, err = up.finish(timeout=60)
    assert code == 2, out + err
    assert f"--grpc-port {port}" in err and len(err.strip().splitlines()) == 1
    assert not up.runs.exists()  # no empty run directory left behind
    assert not up.left_behind()


def test_any_number_of_signals_in_any_order_stops_everything(rover_up):
    up = rover_up("--no-viz")
    up.wait_plant_running()
    for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM, signal.SIGINT):  # a terminal burst
        up.proc.send_signal(sig)
    code, out, err = up.finish(timeout=20)
    assert code == 130, out + err  # a forced stop the user asked for, not a failure
    assert "did not stop" not in err and "FAILED" not in err, err
    assert wait_until(lambda: not up.left_behind(), timeout=5), up.left_behind()


def test_two_ctrl_c_a_moment_apart_force_a_quick_stop_that_is_no_failure(rover_up):
    up = rover_up()  # with the viewer feed, as a new user runs it
    up.wait_plant_running()
    up.proc.send_signal(signal.SIGINT)
    time.sleep(0.1)  # the second Ctrl-C of a user in a hurry
    up.proc.send_signal(signal.SIGINT)
    code, out, err = up.finish(timeout=20)
    assert code == 130, out + err
    assert "did not stop" not in err and "FAILED" not in err and "rover up: service" not in err, err
    assert wait_until(lambda: not up.left_behind(), timeout=5), up.left_behind()


def test_a_clean_realtime_run_ends_without_a_fault(tmp_path):
    """The plant's run ends, the controller stands down: no imu_stale at the end (issue 29)."""
    grpc = str(free_port())
    result = subprocess.run([sys.executable, "-m", "services.cli", "up", "--mode", "realtime",
                             "--distance", "0.5", "--grpc-port", grpc, "--runs-dir",
                             str(tmp_path / "runs"), "--run-name", "t"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    # no fault of the controller (on a loaded machine the plant or the viewer may fall behind:
    # overrun, stale, which are real; imu_stale at the end of the run was not)
    assert re.search(r"^faults", result.stdout, re.M), result.stdout
    assert "imu_stale" not in result.stdout and not re.search(r"^  controller ", result.stdout, re.M), \
        result.stdout
    # the hint opens the file on a port other than the live stream's
    assert f"rerun --port {int(grpc) + 1} {tmp_path / 'runs' / 't' / 'run.rrd'}" in result.stdout
    # every service said goodbye before its token went: the router lost no peer, to the end of
    # the log (the logger stops after every service but the router)
    from services.logger.mcaplog import read_log
    from services.peers import LEAVING_CODE, PEER_LOST_CODE
    codes = [m.message.code for m in read_log(tmp_path / "runs" / "t" / "run.mcap") if m.key.split("/")[2] == "fault"]
    assert PEER_LOST_CODE not in codes and codes.count(LEAVING_CODE) >= 5, codes  # plant .. viz


def test_a_killed_rover_up_takes_its_services_with_it(rover_up):
    up = rover_up("--no-viz")
    up.wait_plant_running()
    assert up.left_behind()
    up.proc.kill()  # no handler runs: the services notice their parent is gone
    up.proc.communicate()
    assert wait_until(lambda: not up.left_behind(), timeout=20, poll=0.2), up.left_behind()


def test_stop_reports_a_service_that_exited_non_zero(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack({"router": ["router", "--listen", endpoint], "logger": ["logger", "--no-such-option"]},
                  tmp_path)
    stack.start("router")
    try:
        stack.wait_port("router", "127.0.0.1", int(endpoint.rsplit(":", 1)[1]), timeout_s=20)
        stack.start("logger")
        assert wait_until(lambda: stack.procs["logger"].poll() is not None, timeout=30)
    finally:
        failures = stack.stop()
    assert [(f.service, f.code) for f in failures] == [("logger", 2)]  # the router stopped cleanly
    assert "unrecognized arguments" in str(failures[0])
    assert stack.stop() == failures  # stopping twice reports the same


def test_a_router_that_never_listens_is_named(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack({"router": ["router", "--listen", endpoint]}, tmp_path)
    stack.start("router")
    try:
        with pytest.raises(ServiceDied, match=r"^router did not accept connections on 127\.0\.0\.1:\d+ "
                                              r"within 1 s") as died:
            stack.wait_port("router", "127.0.0.1", free_port(), timeout_s=1.0)  # not its port
        assert died.value.service == "router"
    finally:
        assert stack.stop() == []



@pytest.mark.parametrize("option, wanted", [
    (["--v-ref", "0"], "--v-ref 0: a run needs a speed above 0"),
    (["--v-ref", "0.1"], "v_ref 0.1 below v_min"),
    (["--seed", "-1"], "--seed -1: seeds are >= 0"),
], ids=["v_ref-0", "v_ref-below-v_min", "seed"])
def test_a_standing_run_or_a_negative_seed_is_refused_before_any_process(tmp_path, option, wanted):
    result = subprocess.run([sys.executable, "-m", "services.cli", "up", "--no-viz", *option],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert wanted in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / "runs").exists()  # nothing was started, not even a run directory


def test_a_taken_router_port_or_a_refused_speed_stops_before_any_process(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "services.cli", "up", "--port", str(port), "--no-viz"],
                                cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and f"--port {port}" in result.stderr
    assert not (tmp_path / "runs").exists()  # nothing was started, not even a run directory
    from services.lab.campaign import run_campaign
    from services.config import ConfigError

    with pytest.raises(ConfigError, match="v_ref 0.1 below v_min"):
        run_campaign(tmp_path / "c", speeds=[0.1], modes=["open"], n_trials=1, progress=False)
    assert not (tmp_path / "c").exists()


def _up(tmp_path: Path, *options: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "up", "--mode", "lockstep", "--no-viz",
                           "--runs-dir", str(tmp_path / "runs"), "--run-name", "t", *options],
                          cwd=tmp_path, capture_output=True, text=True, timeout=240)


def test_a_six_wheel_rover_runs_to_its_summary_with_six_wheels_in_every_message(tmp_path):
    from services.logger.mcaplog import read_log

    result = _up(tmp_path, "--rover", str(Path("configs/rovers/six-wheel.toml").resolve()),
                 "--distance", "2", "--v-ref", "0.4")
    assert result.returncode == 0, result.stderr
    assert "rover six-wheel (6 wheels)" in result.stdout and "v_ref 0.4 m/s" in result.stdout
    assert re.search(r"^left +3 ", result.stdout, re.M) and re.search(r"^right +3 ", result.stdout, re.M)
    truths, ft_keys, commands = 0, set(), 0
    for entry in read_log(tmp_path / "runs" / "t" / "run.mcap"):
        if entry.type_name == "Truth":
            truths += 1
            assert len(entry.message.wheels) == 6
        elif entry.type_name == "WheelCommand":
            commands += 1
            assert len(entry.message.v) == 6 and max(entry.message.v) <= 0.4
        elif entry.type_name == "Wrench":
            ft_keys.add(entry.key.rsplit("/", 1)[-1])
    assert truths > 100 and commands > 20
    assert ft_keys == {"fl", "fr", "ml", "mr", "rl", "rr"}
    final_x = float(re.search(r"ended at X ([-\d.]+) m", result.stdout).group(1))
    assert 1.9 < final_x < 2.1  # --distance 2 reached the plant
    from mcap.reader import make_reader

    with open(tmp_path / "runs" / "t" / "run.mcap", "rb") as f:
        run = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["rover.run"]
    assert run["run"] == "t"  # the run's name, not the file's stem "run"
    assert re.search(r"^faults", result.stdout, re.M)
    # the F/T sensors are sized to the drives (docs/sensors.md): not even the spin-up from
    # rest, the drives at their 8.3 N m peak, saturates a channel
    assert "ft_saturated" not in result.stdout, result.stdout
    assert run["rover"] == "rovers/six-wheel.toml"  # the log names its rover (a bundled file)
    report = subprocess.run([sys.executable, "-m", "services.cli", "report", "runs/t/run.mcap"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr  # its rover from the log: no --rover needed
    assert "six-wheel" in (tmp_path / "runs" / "t" / "run-report" / "report.md").read_text()
    said = report.stdout.strip().splitlines()  # where the report is, not all of it
    assert len(said) == 1 and "report.md" in said[0] and "figures" in said[0], report.stdout


def test_files_that_disagree_are_named_before_anything_starts(tmp_path):
    top = _up(tmp_path, "--v-ref", "1.5", "--controller", "kinematic")
    assert top.returncode == 2 and "v_ref 1.5 above" in top.stderr and "body.top_speed 1.0" in top.stderr
    scenario = tmp_path / "fast.toml"
    scenario.write_text((Path("configs/scenarios/paper.toml").read_text()
                         .replace("truth_rate_hz = 200.0", "truth_rate_hz = 210.0")))
    rates = _up(tmp_path, "--scenario", str(scenario))
    assert rates.returncode == 2
    assert "fast.toml" in rates.stderr and "truth_rate_hz" in rates.stderr
    assert "controller.toml" in rates.stderr and "rate_hz" in rates.stderr
    assert len(rates.stderr.strip().splitlines()) == 1  # one line, no traceback
    assert not (tmp_path / "runs").exists()


def test_rover_help_names_every_service_rover_up_starts():
    result = subprocess.run([sys.executable, "-m", "services.cli", "--help"], capture_output=True,
                            text=True, timeout=30)
    up = " ".join(re.search(r"^ +up +(.*(?:\n {10,}.*)*)", result.stdout, re.M)[1].split())
    assert all(service in up for service in START_ORDER), up
