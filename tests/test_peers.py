"""A peer that freezes or vanishes is a fault naming it (services.peers, `rover router`).

The pure core on an injected clock, then real processes: `rover sensors` frozen (SIGSTOP)
on the secured configs of `rover keys init` (1 s lease), thawed, stopped cleanly; a
`rover controller` killed (a clean `rover up` loses no peer: tests/test_up.py).
"""

from __future__ import annotations

import signal

from schemas.keys import Keys
from schemas.messages import Fault
from services.bus import Bus, BusConfig
from services.keys import init_keys
from services.peers import GRACE_S, PEER_LOST_CODE, Peers
from tests.conftest import accepts, free_port, wait_alive, wait_until


# -- the pure core ------------------------------------------------------------------------------
def test_a_token_gone_without_a_goodbye_is_lost_once_the_grace_has_passed_and_cleared_when_back():
    peers = Peers()
    peers.token("sensors", True, 0.0)
    peers.token("sensors", False, 1.0)  # no goodbye
    assert peers.tick(1.0 + GRACE_S / 2) == []  # a goodbye may still come
    [lost] = peers.tick(1.0 + GRACE_S)
    assert lost.active and lost.name == "sensors" and lost.count == 1 and "sensors vanished" in lost.reason
    assert peers.tick(2.0) == [] and peers.lost == {"sensors"}
    peers.token("sensors", True, 3.0)
    [back] = peers.tick(3.1)
    assert not back.active and back.name == "sensors" and back.count == 1 and peers.lost == set()
    assert peers.tick(3.2) == []


def test_a_goodbye_before_or_after_its_token_goes_is_no_fault():
    peers = Peers()
    for name in ("plant", "logger"):
        peers.token(name, True, 0.0)
    peers.leaving("plant", 1.0)
    peers.token("plant", False, 1.01)
    peers.token("logger", False, 2.0)
    peers.leaving("logger", 2.0 + GRACE_S * 0.9)  # handed to another thread: it came later
    assert peers.tick(10.0) == [] and peers.lost_count == 0


def test_a_stale_goodbye_does_not_excuse_a_later_loss():
    peers = Peers()
    peers.token("viz", True, 0.0)
    peers.leaving("viz", 1.0)  # said goodbye, yet kept its token
    assert peers.tick(1.0 + 2 * GRACE_S) == []
    peers.token("viz", False, 5.0)
    [lost] = peers.tick(5.0 + GRACE_S)
    assert lost.active and lost.name == "viz"


def test_two_peers_lost_are_cleared_only_when_both_are_back():
    peers = Peers()
    for name in ("ground", "groundtruth"):
        peers.token(name, True, 0.0)
        peers.token(name, False, 1.0)
    reports = peers.tick(2.0)
    assert [(r.name, r.count) for r in reports] == [("ground", 1), ("groundtruth", 2)]
    assert "lost now: ground, groundtruth" in reports[-1].reason
    peers.token("ground", True, 3.0)
    assert peers.tick(3.1) == [] and peers.lost == {"groundtruth"}
    peers.token("groundtruth", True, 4.0)
    [cleared] = peers.tick(4.1)
    assert not cleared.active and cleared.count == 2


# -- real processes -----------------------------------------------------------------------------
def _lost(faults: list[Fault]) -> list[tuple[bool, str]]:
    return [(f.active, f.key.rsplit("/", 1)[-1]) for f in faults if f.code == PEER_LOST_CODE]


def test_a_frozen_sensors_is_a_fault_naming_it_cleared_when_it_thaws_and_a_clean_stop_is_none(tmp_path, procs):
    """Secured configs (1 s lease): `rover sensors` frozen with SIGSTOP -> the router's
    ``peer_lost`` fault on fault/router with key alive/sensors; thawed, it reconnects and holds
    its token again -> cleared; stopped with SIGINT (its goodbye) -> no new fault; a `rover
    controller` killed with SIGKILL -> lost."""
    keys = init_keys(tmp_path / "keys", f"tls/127.0.0.1:{free_port()}", target="sim")
    procs.start("router", "--zenoh-config", str(keys.configs["router"]))
    assert wait_until(lambda: accepts(int(keys.rover_endpoint.rsplit(":", 1)[1])), timeout=10)
    faults: list[Fault] = []
    with Bus(BusConfig(zenoh_config=str(keys.configs["logger"])), "watch") as watch:
        watch.subscribe(Keys().fault("router"), Fault, lambda fault, key: faults.append(fault))
        sensors = procs.start("sensors", "--backend", "sim", "--zenoh-config", str(keys.configs["sensors"]))
        controller = procs.start("controller", "--zenoh-config", str(keys.configs["controller"]))
        wait_alive(watch, {"router", "sensors", "controller"}, timeout=30)
        sensors.send_signal(signal.SIGSTOP)
        try:
            assert wait_until(lambda: _lost(faults) == [(True, "sensors")], timeout=15), faults
        finally:
            sensors.send_signal(signal.SIGCONT)
        lost = next(f for f in faults if f.code == PEER_LOST_CODE)
        assert lost.service == "router" and lost.key == "rover/ex1/alive/sensors" and "sensors vanished" in lost.reason
        assert wait_until(lambda: _lost(faults) == [(True, "sensors"), (False, "sensors")], timeout=30), faults
        assert procs.stop(sensors) == 0, procs.output(sensors)  # its goodbye: no fault
        procs.stop(controller, signal.SIGKILL)
        assert wait_until(lambda: len(_lost(faults)) == 3, timeout=15), faults
    assert _lost(faults) == [(True, "sensors"), (False, "sensors"), (True, "controller")]
