"""The run lifecycle (services.runs): services that stay up across a campaign's trials give
each trial exactly what fresh processes give it.

Real processes over a real router on loopback: a lane (services.lab.trials.Lane: `rover
logger --serve`, `rover plant --serve`, sensors, ground truth, controller) runs two trials,
and the second is run again by fresh processes (run_trial, the campaign's runner before the
lanes). Every message of the run in the two logs is compared as decoded (floats exact):
truth, IMU, F/T, prism track, commands, controller status, wheel state.
"""

from __future__ import annotations

import pytest

from services.lab.analysis import read_messages
from services.lab.trials import Lane, Trial, run_trial
from services.logger.mcaplog import read_log

SCENARIO = "scenarios/paper.toml"
DISTANCE_M = 0.6  # a short run: about 1.3 s of simulated time
COMPARED = ("Truth", "Imu", "Wrench", "PrismPosition", "WheelCommand", "ControllerStatus", "WheelState")


def trial(name: str, mode: str, seed: int) -> Trial:
    return Trial(rover_id=name, mode=mode, v_ref=0.5, trial=0, seed=seed, log=f"logs/{name}.mcap")


@pytest.fixture
def lane(router, tmp_path):
    lane = Lane("lane0", router, SCENARIO, tmp_path).start()
    try:
        yield lane
    finally:
        assert lane.close() == []  # every service stopped cleanly


def test_a_lanes_trial_equals_a_fresh_processes_trial(lane, router, tmp_path):
    first = lane.run(trial("kinematic-t1", "kinematic", 1), SCENARIO, tmp_path, distance_m=DISTANCE_M)
    again = lane.run(trial("decel-t0", "decel", 0), SCENARIO, tmp_path, distance_m=DISTANCE_M)
    assert first.ok and again.ok, (first.error, again.error)
    fresh = run_trial(trial("fresh-decel-t0", "decel", 0), router, SCENARIO, tmp_path,
                      [], distance_m=DISTANCE_M)
    assert fresh.ok, fresh.error
    ours = read_messages(tmp_path / again.log, COMPARED)
    theirs = read_messages(tmp_path / fresh.log, COMPARED)
    for name in COMPARED:
        assert ours[name], name
        assert len(ours[name]) == len(theirs[name]), name
        assert ours[name] == theirs[name], name  # bit for bit: msgspec compares every field
    assert ours["Truth"][-1].done
    # the lane's first trial is another run (another law and seed): not a copy
    assert read_messages(tmp_path / first.log, ["Truth"])["Truth"] != ours["Truth"]


def test_each_run_has_its_own_complete_file_with_its_request(lane, tmp_path):
    done = [lane.run(trial(f"open-t{k}", "open", 7 + k), SCENARIO, tmp_path, distance_m=DISTANCE_M)
            for k in range(2)]
    assert all(t.ok for t in done), [t.error for t in done]
    for t in done:
        got = list(read_log(tmp_path / t.log))  # indexed and finished: read_log needs the summary
        requests = [m.message for m in got if m.type_name == "RunRequest"]
        assert (requests[0].run, requests[0].seed) == (t.rover_id, t.seed)
        truths = [m.message for m in got if m.type_name == "Truth"]
        assert truths[0].stamp_ns == 0 and truths[-1].done  # the whole run, from its start
        assert len({m.seq for m in truths}) == len(truths)
        log_times = [m.log_time_ns for m in got if m.type_name == "Truth"]
        assert log_times == [m.stamp_ns for m in truths]  # the run's own clock (simulated)


def test_a_refused_request_fails_its_trial_and_the_lane_goes_on(lane, tmp_path):
    too_fast = Trial(rover_id="decel-too-fast", mode="decel", v_ref=9.0, trial=0, seed=0, log="logs/bad.mcap")
    bad = lane.run(too_fast, SCENARIO, tmp_path, distance_m=DISTANCE_M)
    assert not bad.ok and "controller" in bad.error and "top_speed" in bad.error
    good = lane.run(trial("decel-t0", "decel", 0), SCENARIO, tmp_path, distance_m=DISTANCE_M)
    assert good.ok, good.error
    assert read_messages(tmp_path / good.log, ["Truth"])["Truth"][-1].done


def test_a_ctrl_c_waits_for_every_lane_to_close_before_it_propagates(monkeypatch, tmp_path):
    """run_lanes re-raises a Ctrl-C only once every lane has stopped its run and closed (its
    services and its zenoh session): a Ctrl-C that interrupts Thread.join in CPython 3.11
    marks the still-running thread stopped, and the campaign then exited under a lane still
    closing its session (SIGABRT, "exception not rethrown"). The lane here is a stand-in
    whose run waits for the cancel and whose close takes 0.5 s; the Ctrl-C is a real SIGINT."""
    import os
    import signal
    import threading
    import time

    from services.lab import trials as trials_module

    events: list[str] = []

    class SlowToCloseLane:
        def __init__(self, *args, **kwargs):
            pass

        def start(self):
            return self

        def run(self, trial, scenario, out, cancel, distance_m):
            events.append("run")
            cancel.wait()  # a trial in progress until the Ctrl-C cancels it
            trial.error = "cancelled"
            return trial

        def close(self):
            time.sleep(0.5)
            events.append("closed")
            return []

    monkeypatch.setattr(trials_module, "Lane", SlowToCloseLane)
    done: list = []
    cancel = threading.Event()
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal gives it
    sigint = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    try:
        sigint.start()
        with pytest.raises(KeyboardInterrupt):
            trials_module.run_lanes([trial("t0", "decel", 0), trial("t1", "decel", 1)], 1,
                                    "tcp/127.0.0.1:1", SCENARIO, tmp_path, "rovers/ex1.toml", None,
                                    cancel, done.append)
    finally:
        sigint.cancel()
        signal.signal(signal.SIGINT, previous)
    assert events == ["run", "closed"]  # the lane had closed when the Ctrl-C came out
    assert done == []  # the cancelled trial is not reported as done; t1 never started
