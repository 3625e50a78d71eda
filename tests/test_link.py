"""The ground link (issue 22): holes counted from the publishers' seq, the logger's faults
and records of them, and the router's view toward the ground over a real veth pair.

The link's timing (the rover's loop never stopping, the link back within 2 s) is measured by
bench/link.py, not asserted here.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest
from mcap.reader import make_reader

from schemas.keys import Keys
from schemas.messages import Fault, Imu, Vec3
from services.bus import TX_QUEUE, Bus, BusConfig, ground_view, router_qos
from services.logger.holes import HOLE_CODE, Holes
from services.logger.mcaplog import LogWriter
from services.logger.tools import format_summary, summarize
from tests.conftest import ROOT, accepts, free_port, wait_alive, wait_until

KEYS = Keys()


def imu(seq: int) -> Imu:
    return Imu(stamp_ns=seq * 5_000_000, seq=seq, gyro=Vec3(0.0, 0.0, 0.0), accel=Vec3(0.0, 0.0, 9.81),
               mag=Vec3(2e-5, 0.0, -4e-5))


# -- the pure core ----------------------------------------------------------------------------
def test_a_jump_in_seq_is_a_hole_of_that_many_messages_per_key():
    holes = Holes()
    t = 0.0
    for seq in [*range(10), *range(15, 20)]:  # 10..14 never arrived
        lost = holes.on_message("imu", seq, t)
        t += 0.005
    assert holes.totals == {"imu": 5} and holes.holes == {"imu": 1} and lost == 0
    for seq in (0, 1, 2):  # another key, in order: no hole
        assert holes.on_message("ft/fl", seq, t) == 0
    assert holes.lost == 5 and holes.metadata() == {"imu": "5", "total": "5", "holes": "1",
                                                    "link_down_at_end": "false"}
    report = holes.tick(t)  # reported at the next tick, then cleared at the one after
    assert report.active and report.key == "imu" and report.total == 5 and "lost 5 on imu" in report.reason
    cleared = holes.tick(t + 0.1)
    assert not cleared.active and cleared.total == 5
    assert holes.tick(t + 0.2) is None  # nothing changed: nothing to say


def test_while_the_link_is_down_the_hole_is_open_and_counted_when_it_is_back():
    holes = Holes()
    for seq in range(100):
        holes.on_message("imu", seq, seq * 0.005)
    holes.link(False, 0.6)  # the router's token went
    down = holes.tick(0.7)
    assert down.active and "link to the router is down" in down.reason and down.total == 0
    assert holes.tick(1.5) is None  # still down: said once
    holes.link(True, 2.0)
    assert holes.on_message("imu", 400, 2.1) == 300  # 100..399 were sent meanwhile
    counted = holes.tick(2.2)
    assert counted.active and counted.total == 300 and counted.key == "imu"
    assert not holes.tick(2.3).active and holes.metadata()["link_down_at_end"] == "false"
    holes.link(False, 3.0)
    assert holes.metadata()["link_down_at_end"] == "true"


def test_many_small_holes_make_one_report_per_tick():
    holes = Holes()
    for seq in range(0, 2000, 2):  # every other message lost on three keys
        for key in ("imu", "ft/fl", "ft/fr"):
            holes.on_message(key, seq, seq * 0.001)
    report = holes.tick(2.0)
    assert report.active and report.key == "" and report.total == 3 * 999
    assert holes.tick(2.1).active is False


def test_a_restarted_publisher_is_no_hole_and_publishers_of_one_key_are_apart():
    holes = Holes()
    for seq in range(5):
        holes.on_message("fault/ground", seq, seq * 0.1, publisher="logger")
        holes.on_message("fault/ground", seq, seq * 0.1, publisher="viz")  # interleaved: no hole
    assert holes.on_message("fault/ground", 0, 1.0, publisher="logger") == 0  # restarted
    assert holes.on_message("fault/ground", 1, 1.1, publisher="logger") == 0
    assert holes.totals == {} and holes.restarts == {"fault/ground": 1}
    assert holes.on_message("fault/ground", 9, 1.2, publisher="viz") == 4  # 5..8 lost


def test_log_info_shows_the_messages_missing_from_a_file_per_key(tmp_path):
    path = tmp_path / "holes.mcap"
    with open(path, "wb") as f:
        writer = LogWriter(f, KEYS, clock="stamp")
        for seq in [*range(10), *range(13, 20)]:
            writer.write(msgspec_encode(imu(seq)), KEYS.imu, time.time_ns())
        writer.finish()
    summary = summarize(path)
    assert summary.keys[KEYS.imu].lost == 3 and summary.keys[KEYS.imu].count == 17
    text = format_summary(summary)
    assert "LOST: 3 messages missing from the file" in text


def msgspec_encode(message) -> bytes:
    import msgspec
    return msgspec.msgpack.encode(message)


# -- the logger over the bus ------------------------------------------------------------------
def _router(procs, endpoint: str, *extra: str):
    proc = procs.start("router", "--listen", endpoint, *extra)
    port = int(endpoint.rsplit(":", 1)[1])
    assert wait_until(lambda: accepts(port), timeout=10), "router did not come up"
    return proc


def test_the_logger_faults_while_the_link_is_down_and_counts_every_message_lost(tmp_path, procs):
    """The router dies (SIGKILL) in the middle of a 200 Hz stream and comes back on its port:
    while it is gone the logger's ``log_hole`` fault is active (in its own file: nobody else
    can hear it), when the stream is back the count, then the fault clears; the count in
    the file's ``rover.holes`` record (read with the mcap library), in the summary line and
    in `rover log info` is exactly the number of sent messages missing from the file. On a
    rover other than ex1: the router's token is the rover's (`rover router --rover-id`)."""
    keys = Keys("mars2")
    rover = ("--rover-id", keys.rover_id)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(procs, endpoint, *rover)
    out = tmp_path / "holes.mcap"
    logger = procs.start("logger", "--out", str(out), "--connect", endpoint, *rover)
    sent = 0
    with Bus(BusConfig(connect=[endpoint], rover_id=keys.rover_id), "sensors") as bus:
        wait_alive(bus, {"logger", "router"})
        pub = bus.publisher(keys.imu, reliable_block=True)

        def stream(n: int) -> None:
            nonlocal sent
            for _ in range(n):
                pub.put(imu(sent))
                sent += 1
                time.sleep(0.005)

        stream(100)
        procs.stop(router, signal.SIGKILL)
        stream(100)  # into the void
        router = _router(procs, endpoint, *rover)
        wait_alive(bus, {"logger", "router"})
        stream(100)
        time.sleep(0.5)
    assert procs.stop(logger) == 0, procs.output(logger)
    from services.logger.mcaplog import read_log
    got = list(read_log(out))
    seqs = {m.message.seq for m in got if m.key == keys.imu}
    missing = sent - len(seqs)
    assert 50 <= missing < sent and max(seqs) == sent - 1
    hole = [m.message for m in got if isinstance(m.message, Fault) and m.message.code == HOLE_CODE]
    assert hole[0].active and "link to the router is down" in hole[0].reason, hole
    assert hole[-1].active is False and hole[-1].count == missing, hole
    assert any(f.active and f.count == missing for f in hole)
    assert f"lost in holes {missing})" in procs.output(logger)
    with open(out, "rb") as f:
        meta = {r.name: dict(r.metadata) for r in make_reader(f).iter_metadata()}
    assert meta["rover.holes"][keys.imu] == meta["rover.holes"]["total"] == str(missing)
    assert meta["rover.logger"]["holes_lost"] == str(missing)
    info = subprocess.run([sys.executable, "-m", "services.cli", "log", "info", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert f"{keys.imu}={missing}" in info.stdout and f"LOST: {missing} messages missing" in info.stdout


def test_a_drop_message_is_not_lost_at_its_source_while_its_link_drains_slowly(procs):
    """The realtime plant's state/wheels (DROP, between express BLOCK truths) was lost at the
    plant itself whenever its transmit thread fell 1 ms behind (zenoh's 2-batch queue): here
    the link stops draining (the router paused, tiny socket buffers) while six 30 kB BLOCK
    messages take six batches, then one DROP message is put: every session of the stack
    queues it (services.bus.TX_QUEUE) and it arrives once the link drains."""
    port = free_port()
    router = procs.start("router", "--listen", f"tcp/127.0.0.1:{port}#so_rcvbuf=4096")
    assert wait_until(lambda: accepts(port), timeout=10), "router did not come up"
    got = {"block": 0, "drop": 0}
    with Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), "reader") as reader, \
            Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}#so_sndbuf=4096"]), "plant") as plant:
        reader.subscribe_raw(KEYS.truth, lambda payload, key: got.__setitem__("block", got["block"] + 1))
        reader.subscribe_raw(KEYS.state_wheels, lambda payload, key: got.__setitem__("drop", got["drop"] + 1))
        block = plant.publisher(KEYS.truth, reliable_block=True)
        drop = plant.publisher(KEYS.state_wheels, express=False)
        block.put_raw(b"ready")
        assert wait_until(lambda: got["block"] == 1, timeout=10), "the reader never heard the publisher"
        router.send_signal(signal.SIGSTOP)
        try:
            blocked = threading.Thread(target=lambda: [block.put_raw(bytes(30_000)) for _ in range(6)])
            blocked.start()  # with zenoh's 2 batches the third put waits here for the router
            time.sleep(0.3)  # the six puts have taken what batches there are
            drop.put_raw(b"state")
        finally:
            router.send_signal(signal.SIGCONT)
        blocked.join(10)
        assert wait_until(lambda: got["block"] == 7 and got["drop"] == 1, timeout=10), got
    assert got == {"block": 7, "drop": 1}


# -- the router toward the ground, over a veth pair -----------------------------------------
def _netns_missing() -> str | None:
    if os.geteuid() != 0:
        return "needs root for network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    r = subprocess.run(["ip", "netns", "add", "t22-check"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", "t22-check"], capture_output=True)
    return None


@pytest.fixture
def two_hosts():
    """A rover and a ground namespace joined by a veth pair: (rover ns, ground ns, rover
    interface, rover address)."""
    why = _netns_missing()
    if why:
        pytest.skip(f"network namespaces: {why}")
    tag = f"t22{os.getpid() % 10000}"
    rover, ground = f"{tag}r", f"{tag}g"
    try:
        for ns in (rover, ground):
            subprocess.run(["ip", "netns", "add", ns], check=True)
            subprocess.run(["ip", "-n", ns, "link", "set", "lo", "up"], check=True)
        subprocess.run(["ip", "link", "add", f"{tag}a", "netns", rover, "type", "veth", "peer", "name",
                        f"{tag}b", "netns", ground], check=True)
        for ns, dev, ip in ((rover, f"{tag}a", "10.223.0.1"), (ground, f"{tag}b", "10.223.0.2")):
            subprocess.run(["ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev], check=True)
            subprocess.run(["ip", "-n", ns, "link", "set", dev, "up"], check=True)
        yield rover, ground, f"{tag}a", "10.223.0.1"
    finally:
        for ns in (rover, ground):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_the_ground_view_is_downsampled_out_of_the_radio_and_loopback_keeps_every_message(two_hosts, tmp_path):
    """`rover router --ground-view-hz 5 --ground-interface IFACE` in the rover namespace: 200
    IMU samples at 100 Hz reach a subscriber on the rover's loopback all, and one in the
    ground namespace (over the veth) at most about 5 a second."""
    rover, ground, iface, address = two_hosts
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    listen = f"tcp/0.0.0.0:{port}"
    script = (
        "import sys, time, json\n"
        "from services.bus import Bus, BusConfig\n"
        "got = []\n"
        "with Bus(BusConfig(connect=[sys.argv[1]]), 'probe') as bus:\n"
        "    bus.subscribe_raw(bus.keys.imu, lambda p, k: got.append(1))\n"
        "    print('ready', flush=True)\n"
        "    sys.stdin.readline()\n"
        "print(len(got), flush=True)\n")
    procs = []
    try:
        procs.append(subprocess.Popen(["ip", "netns", "exec", rover, sys.executable, "-m", "services.cli", "router",
                                       "--listen", listen, "--ground-view-hz", "5", "--ground-interface", iface],
                                      cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True))
        assert "ground view out of" in procs[0].stdout.readline()
        readers = {}
        for name, ns, where in (("rover", rover, f"tcp/127.0.0.1:{port}"), ("ground", ground, f"tcp/{address}:{port}")):
            p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", script, where], cwd=ROOT, env=env,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            procs.append(p)
            readers[name] = p
            assert p.stdout.readline().strip() == "ready"
        publisher = (
            "import sys, time\n"
            "from services.bus import Bus, BusConfig\n"
            "from tests.test_link import imu\n"
            "with Bus(BusConfig(connect=[sys.argv[1]]), 'sensors') as bus:\n"
            "    pub = bus.publisher(bus.keys.imu, reliable_block=True)\n"
            "    time.sleep(0.5)\n"
            "    for i in range(200):\n"
            "        pub.put(imu(i)); time.sleep(0.01)\n"
            "    time.sleep(0.5)\n")
        subprocess.run(["ip", "netns", "exec", rover, sys.executable, "-c", publisher, f"tcp/127.0.0.1:{port}"],
                       cwd=ROOT, env=env, check=True, timeout=60)
        counts = {}
        for name, p in readers.items():
            out, _ = p.communicate("\n", timeout=30)
            counts[name] = int(out.split()[-1])
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    assert counts["rover"] == 200
    assert 1 <= counts["ground"] <= 30  # about 2-3 s of stream at 5 Hz (zenoh's rate limit)


def test_every_router_of_the_stack_forwards_with_drop_and_the_ground_view_spares_faults():
    """The shipped rover router and the default router (`rover up`, `rover router`) carry
    router_qos (`rover keys init`'s: tests/test_security.py); the ground view is for one
    interface and leaves faults alone."""
    import json
    import zenoh

    shipped = zenoh.Config.from_file(str(ROOT / "configs" / "zenoh" / "rover-router.json5"))
    default = BusConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_port()}"]).zenoh()
    for cfg in (shipped, default):
        rules = json.loads(cfg.get_json("qos/network"))
        given = [{k: v for k, v in r.items() if v is not None} for r in rules]
        for r in given:
            r["overwrite"] = {k: v for k, v in r["overwrite"].items() if v is not None}
        assert given == router_qos()
    client = BusConfig(connect=[f"tcp/127.0.0.1:{free_port()}"]).zenoh()
    assert json.loads(client.get_json("qos/network")) == []  # a publisher's BLOCK holds on its own link
    for cfg in (shipped, default, client):  # a DROP put waits for a batch as long at its source
        assert json.loads(cfg.get_json("transport/link/tx/queue/size/data")) == TX_QUEUE["size"]["data"]
        assert json.loads(cfg.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop")) \
            == TX_QUEUE["congestion_control"]["drop"]["wait_before_drop"]
    ground = zenoh.Config.from_file(str(ROOT / "configs" / "zenoh" / "ground-station.json5"))
    for cfg in (shipped, ground):  # a frozen or unreachable session is closed after about 1 s
        assert json.loads(cfg.get_json("transport/link/tx/lease")) == 1000
    [view] = ground_view("wlan0", 10.0)
    assert view["interfaces"] == ["wlan0"] and view["flows"] == ["egress"]
    assert all("/fault" not in r["key_expr"] and "/alive" not in r["key_expr"] for r in view["rules"])
    assert {r["freq"] for r in view["rules"]} == {10.0}
