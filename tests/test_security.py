"""The secured link: `rover keys init`, TLS with client certificates, logins, access rules,
and the message size cap. A denied put is dropped silently by the router, so every check is
on the receiving side: what arrives at a subscriber, what reaches the bridge's driver."""

from __future__ import annotations

import copy
import datetime
import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from schemas.keys import Keys
from schemas.messages import Fault, Imu, PrismPosition, Vec3, WheelCommand
from services.bus import IDENTITY_METADATA, MAX_MESSAGE_BYTES, TX_QUEUE, Bus, BusConfig, BusError, router_qos
from services.config import ConfigError
from services.keys import IDENTITIES, LEASE_MS, TARGETS, access_control, init_keys, parse_endpoint
from tests.conftest import ROOT, accepts, free_port, wait_alive, wait_until

ENC = msgspec.msgpack.Encoder()
CMD_KEY = "rover/ex1/cmd/wheels"


def load_json5(path: Path) -> dict:
    """The generated files are JSON below their // comment lines."""
    return json.loads("".join(line for line in path.read_text().splitlines(True) if not line.startswith("//")))


def command(i: int, v: float = 0.61) -> bytes:
    """A driving command with speeds no controller sends (a spin), fresh on this clock."""
    return ENC.encode(WheelCommand(stamp_ns=time.monotonic_ns(), seq=i, mode="decel",
                                   imu_stamp_ns=time.monotonic_ns(), tick=i, v=[v, -v, v, -v]))


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """One CA and a real rover's configs for the module (key generation is the slow part), on a
    free port."""
    return init_keys(tmp_path_factory.mktemp("keys") / "rover", f"tls/127.0.0.1:{free_port()}",
                     target="rover")


@pytest.fixture(scope="module")
def sim_keys(tmp_path_factory):
    """A simulation's keys (the plant, no bridge), on a free port."""
    return init_keys(tmp_path_factory.mktemp("keys") / "sim", f"tls/127.0.0.1:{free_port()}",
                     target="sim")


def variant(keys, tmp_path: Path, name: str, change) -> str:
    """A copy of ``name``'s config changed by ``change(cfg)``, failing fast (1 s) if refused."""
    cfg = copy.deepcopy(load_json5(keys.configs[name]))
    cfg["connect"]["timeout_ms"] = 1000
    change(cfg)
    path = tmp_path / f"variant-{len(list(tmp_path.glob('variant-*')))}.json5"
    path.write_text(json.dumps(cfg))
    return str(path)


def _start_router(procs, keys):
    """`rover router` on ``keys``' router.json5; returns the keys once it listens."""
    procs.start("router", "--zenoh-config", str(keys.configs["router"]))
    port = int(keys.rover_endpoint.rsplit(":", 1)[1])
    assert wait_until(lambda: accepts(port), timeout=10), "secured router did not come up"
    return keys


@pytest.fixture
def secured_router(procs, keys):
    """A secured router of a real rover's keys."""
    return _start_router(procs, keys)


# -- the files ------------------------------------------------------------------------------
def test_keys_init_writes_a_ca_certificates_logins_and_configs_zenoh_accepts(keys):
    d = keys.directory
    for name in ("router", "controller", "sensors", "bridge", "logger", "ground", "groundtruth", "viz", "foxglove"):
        zenoh.Config.from_file(str(d / f"{name}.json5"))  # every one usable with --zenoh-config
        assert (d / f"{name}.pem").exists() and (d / f"{name}-key.pem").exists()
    # a real rover has no plant: no identity may publish the simulated truth
    assert not (d / "plant.json5").exists() and not (d / "plant.pem").exists()
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ("router", *TARGETS["rover"]):
        cert = x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        usages = set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
        # only the router's certificate can serve: a stolen service key cannot pose as the router
        assert (ExtendedKeyUsageOID.SERVER_AUTH in usages) == (name == "router")
        assert cert.not_valid_after_utc - cert.not_valid_before_utc > datetime.timedelta(days=365)
    router_names = x509.load_pem_x509_certificate((d / "router.pem").read_bytes()).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert "127.0.0.1" in {str(ip) for ip in router_names.get_values_for_type(x509.IPAddress)}
    for secret in ["ca-key.pem", "users.txt", *(f"{n}-key.pem" for n in ("router", *TARGETS["rover"])),
                   *(f"{n}.json5" for n in TARGETS["rover"])]:
        assert stat.S_IMODE(os.stat(d / secret).st_mode) == 0o600, secret
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())
    assert set(users) == set(TARGETS["rover"]) and len(set(users.values())) == len(users)
    for name in TARGETS["rover"]:
        cfg = load_json5(d / f"{name}.json5")
        assert cfg["mode"] == "client" and cfg["transport"]["link"]["protocols"] == ["tls"]
        assert cfg["transport"]["auth"]["usrpwd"] == {"user": name, "password": users[name]}
        assert cfg["transport"]["link"]["tls"]["enable_mtls"] is True
        assert cfg["low_pass_filter"][0]["size_limit"] == MAX_MESSAGE_BYTES
        assert cfg["metadata"] == {IDENTITY_METADATA: name}  # its faults go on fault/<name>
        assert cfg["transport"]["link"]["tx"]["queue"] == TX_QUEUE  # a DROP put is not lost at its source
        assert cfg["transport"]["link"]["tx"]["lease"] == LEASE_MS  # a frozen one is noticed in about 1 s
    router = load_json5(d / "router.json5")
    assert router["qos"]["network"] == router_qos()  # the router never waits for a reader
    assert router["listen"]["endpoints"] == [keys.rover_endpoint]
    assert router["access_control"]["default_permission"] == "deny"
    assert router["low_pass_filter"][0]["size_limit"] == MAX_MESSAGE_BYTES


def test_a_radio_endpoint_adds_a_listener_and_the_ground_station_connects_there(tmp_path):
    keys = init_keys(tmp_path / "k", "tls/192.168.1.10:7447", target="rover")
    router = load_json5(keys.configs["router"])
    assert router["listen"]["endpoints"] == ["tls/127.0.0.1:7447", "tls/192.168.1.10:7447"]
    assert load_json5(keys.configs["ground"])["connect"]["endpoints"] == ["tls/192.168.1.10:7447"]
    assert load_json5(keys.configs["controller"])["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
    names = x509.load_pem_x509_certificate((keys.directory / "router.pem").read_bytes()).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in names.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "192.168.1.10"}


def test_keys_init_never_overwrites_and_names_a_bad_endpoint(tmp_path):
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "ca.pem").write_text("an earlier CA")
    with pytest.raises(ConfigError, match="not empty"):
        init_keys(tmp_path / "used", target="rover")
    assert (tmp_path / "used" / "ca.pem").read_text() == "an earlier CA"
    for bad in ("tcp/1.2.3.4:7447", "tls/1.2.3.4", "tls/1.2.3.4:0", "tls/a b:1"):
        with pytest.raises(ConfigError, match="--router-endpoint"):
            parse_endpoint(bad)
    assert parse_endpoint("tls/[::1]:7447") == ("::1", 7447)
    result = subprocess.run([sys.executable, "-m", "services.cli", "keys", "init", str(tmp_path / "used"),
                             "--for", "rover"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "not empty" in result.stderr
    # which rover is not guessed: a real rover must not get the plant's truth by default
    result = subprocess.run([sys.executable, "-m", "services.cli", "keys", "init", str(tmp_path / "new")],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--for" in result.stderr and not (tmp_path / "new").exists()


def test_the_access_rules_deny_by_default_and_give_each_key_one_writer():
    acl = access_control()
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert all(rule["permission"] == "allow" for rule in acl["rules"])
    puts = _puts(acl)
    writers = lambda key: sorted(who for who, keys in puts.items() if key in keys)  # noqa: E731
    assert writers("rover/ex1/cmd/wheels") == writers("rover/ex1/controller/status") == ["controller"]
    assert writers("rover/ex1/imu") == writers("rover/ex1/ft/*") == ["sensors"]
    assert writers("rover/ex1/truth") == ["plant"]
    assert writers("rover/ex1/groundtruth/prism") == ["groundtruth"]
    assert writers("rover/ex1/state/wheels") == ["bridge", "plant"]  # the catalogue: one of them per target
    for target, state_writer in (("rover", "bridge"), ("sim", "plant")):  # one clock per key
        one = _puts(access_control(identities={n: IDENTITIES[n] for n in TARGETS[target]}))
        assert sorted(who for who, keys in one.items() if "rover/ex1/state/wheels" in keys) == [state_writer]
        assert any("rover/ex1/truth" in keys for keys in one.values()) == (target == "sim")
    for name in IDENTITIES:  # faults in its own name only, and its own token only
        assert sorted(k for k in puts[name] if "/fault/" in k) == [f"rover/ex1/fault/{name}"]
        assert {k for r in acl["rules"] if "liveliness_token" in r["messages"] and r["flows"] == ["ingress"]
                and r["id"] == f"alive-{name}" for k in r["key_exprs"]} == {f"rover/ex1/alive/{name}"}
    every = {k for keys in puts.values() for k in keys}
    assert all(k.startswith("rover/ex1/") and "**" not in k for k in every)
    other = access_control(Keys("mars2"))  # the rules are for one rover id
    assert "rover/mars2/cmd/wheels" in json.dumps(other) and "rover/ex1" not in json.dumps(other)
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert all(s["cert_common_names"] == [i] and s["usernames"] == [i] for i, s in subjects.items())


def _puts(acl: dict) -> dict[str, set[str]]:
    """identity -> the keys its policy lets it put on."""
    rules = {rule["id"]: rule for rule in acl["rules"]}
    return {p["subjects"][0]: {k for r in p["rules"] for k in rules[r]["key_exprs"]
                               if "put" in rules[r]["messages"] and rules[r]["flows"] == ["ingress"]}
            for p in acl["policies"]}


# -- real processes on loopback ---------------------------------------------------------------
def test_only_the_controller_identity_puts_commands_that_arrive(secured_router, tmp_path):
    keys = secured_router
    got: list[bytes] = []
    with Bus(BusConfig(zenoh_config=str(keys.configs["bridge"])), "bridge") as bridge:
        bridge.subscribe_raw(CMD_KEY, lambda payload, key: got.append(payload))
        delivered = {}
        for who in ("sensors", "groundtruth", "logger", "viz", "foxglove", "ground", "controller"):
            with Bus(BusConfig(zenoh_config=str(keys.configs[who])), who) as session:
                pub = session.publisher(CMD_KEY, reliable_block=True)
                time.sleep(0.2)  # the publisher learns of the bridge's subscriber
                before = len(got)
                for i in range(50):
                    pub.put_raw(command(i))
                    session._session.put("rover/ex1/**", command(i))  # a wildcard put: not a way round
                if who == "controller":
                    assert wait_until(lambda: len(got) - before >= 50, timeout=5)
                else:
                    time.sleep(0.5)
                delivered[who] = len(got) - before
    assert delivered == {"sensors": 0, "groundtruth": 0, "logger": 0, "viz": 0, "foxglove": 0, "ground": 0,
                         "controller": 50}


def test_no_certificate_login_or_identity_of_this_ca_gets_a_command_through(secured_router, tmp_path,
                                                                            tmp_path_factory):
    keys = secured_router
    other = init_keys(tmp_path_factory.mktemp("other") / "ca", keys.rover_endpoint, target="rover")  # another CA
    tls_port = keys.rover_endpoint.rsplit(":", 1)[1]
    users = dict(line.split(":", 1) for line in (keys.directory / "users.txt").read_text().splitlines())

    def plain(cfg):  # plain TCP to the TLS port
        cfg["connect"]["endpoints"] = [f"tcp/127.0.0.1:{tls_port}"]
        del cfg["transport"]["link"]["protocols"]

    def no_cert(cfg):
        tls = cfg["transport"]["link"]["tls"]
        del tls["connect_private_key"], tls["connect_certificate"]

    def other_ca(cfg):
        tls = cfg["transport"]["link"]["tls"]
        tls["connect_private_key"] = str(other.directory / "controller-key.pem")
        tls["connect_certificate"] = str(other.directory / "controller.pem")

    def no_login(cfg):
        del cfg["transport"]["auth"]

    def wrong_password(cfg):
        cfg["transport"]["auth"]["usrpwd"]["password"] = "guess"

    refused = {name: variant(keys, tmp_path, "controller", change) for name, change in
               (("plain_tcp", plain), ("no_certificate", no_cert), ("other_ca", other_ca),
                ("no_login", no_login), ("wrong_password", wrong_password))}
    for name, path in refused.items():
        with pytest.raises(BusError):
            Bus(BusConfig(zenoh_config=path), "controller").close()
    # sessions that open: a peer (opens alone when refused), the sensors' certificate with the
    # controller's login, the controller's certificate with the sensors' login
    peer = variant(keys, tmp_path, "controller", lambda c: (plain(c), no_cert(c), no_login(c),
                                                            c.update(mode="peer")))
    mixed = variant(keys, tmp_path, "sensors", lambda c: c["transport"]["auth"]["usrpwd"].update(
        user="controller", password=users["controller"]))
    swapped = variant(keys, tmp_path, "controller", lambda c: c["transport"]["auth"]["usrpwd"].update(
        user="sensors", password=users["sensors"]))
    got: list[bytes] = []
    sent = 0
    with Bus(BusConfig(zenoh_config=str(keys.configs["bridge"])), "bridge") as bridge:
        bridge.subscribe_raw(CMD_KEY, lambda payload, key: got.append(payload))
        for path in (peer, mixed, swapped):
            try:
                session = Bus(BusConfig(zenoh_config=path), "controller")
            except BusError:
                continue  # refused at once: nothing sent
            with session:
                pub = session.publisher(CMD_KEY, reliable_block=True)
                time.sleep(0.2)
                for i in range(40):
                    pub.put_raw(command(i))
                    sent += 1
        time.sleep(0.5)
    assert sent >= 100 and got == []


def test_the_secured_bridge_drives_the_controller_and_nobody_else(secured_router, procs, tmp_path):
    """With the secured configs, 0 of >= 100 unauthorised commands reach `rover bridge`'s
    driver; the authorised controller identity's commands, sent the same way (at 50 Hz,
    answering the newest IMU sample of the real stream), do."""
    keys = secured_router
    driver_log = tmp_path / "driver.jsonl"
    procs.start("bridge", "--zenoh-config", str(keys.configs["bridge"]), "--driver-log", str(driver_log))
    latest: list[int] = []
    feeding = threading.Event()

    def drive(session: Bus, v: float, n: int = 60) -> None:
        pub = session.publisher(CMD_KEY, reliable_block=True)
        time.sleep(0.2)
        for i in range(n):
            stamp = latest[-1]
            pub.put_raw(ENC.encode(WheelCommand(stamp_ns=stamp, seq=i, mode="decel", imu_stamp_ns=stamp,
                                                tick=i, v=[v, -v, v, -v])))
            time.sleep(0.02)

    with Bus(BusConfig(zenoh_config=str(keys.configs["ground"])), "ground") as ground, \
            Bus(BusConfig(zenoh_config=str(keys.configs["sensors"])), "sensors") as sensors:
        wait_alive(ground, {"bridge"})
        imu_pub = sensors.publisher(sensors.keys.imu, reliable_block=True)

        def feed():  # the IMU stream the bridge sees, stamped on this clock
            i = 0
            while not feeding.is_set():
                latest.append(time.monotonic_ns())
                imu_pub.put(Imu(stamp_ns=latest[-1], seq=i, gyro=Vec3(0.0, 0.0, 0.0),
                                accel=Vec3(0.0, 0.0, 9.81), mag=Vec3(2e-5, 0.0, -4e-5)))
                i += 1
                time.sleep(0.005)

        feeder = threading.Thread(target=feed)
        feeder.start()
        try:
            assert wait_until(lambda: latest, timeout=2)
            for who in ("sensors", "ground"):  # 120 commands of identities that may not command
                with Bus(BusConfig(zenoh_config=str(keys.configs[who])), who) as session:
                    drive(session, 0.61)
            with Bus(BusConfig(zenoh_config=str(keys.configs["controller"])), "controller") as session:
                drive(session, 0.33)
                assert wait_until(lambda: sum(_driven(driver_log, 0.33)) > 0, timeout=2)
        finally:
            feeding.set()
            feeder.join()
    assert sum(_driven(driver_log, 0.61)) == 0  # of 120


def _driven(path: Path, v: float) -> list[int]:
    lines = path.read_text().splitlines() if path.exists() else []
    return [1 for line in lines if json.loads(line)["v"] == [v, -v, v, -v]]


def test_a_message_over_the_cap_never_arrives(secured_router, router, tmp_path):
    """Over the generated configs, and over the default (plain loopback) bus alike."""
    keys = secured_router
    small, big = b"x" * 1000, b"y" * (MAX_MESSAGE_BYTES + 1)
    cases = [(BusConfig(zenoh_config=str(keys.configs["logger"])),
              BusConfig(zenoh_config=str(keys.configs["controller"]))),
             (BusConfig(connect=[router]), BusConfig(connect=[router]))]
    for sub_config, pub_config in cases:
        got: list[int] = []
        with Bus(sub_config, "logger") as sub, Bus(pub_config, "controller") as pub_bus:
            sub.subscribe_raw(CMD_KEY, lambda payload, key: got.append(len(payload)))
            pub = pub_bus.publisher(CMD_KEY, reliable_block=True)
            time.sleep(0.3)
            for payload in (big, small, b"z" * (10 << 20), small):
                pub.put_raw(payload)
            assert wait_until(lambda: len(got) >= 2, timeout=5)
            time.sleep(0.3)
        assert got == [1000, 1000], sub_config


@pytest.fixture
def secured_sim_router(procs, sim_keys):
    """A secured router of a simulation's keys."""
    return _start_router(procs, sim_keys)


def test_the_prism_track_comes_from_the_groundtruth_identity_and_faults_only_in_ones_own_name(
        secured_sim_router):
    """Counted at a subscriber: the groundtruth identity's prism readings arrive, the ground's
    do not; a service's faults go out in its identity's name (the ground's logger on
    fault/ground), and a put in another's name (fault/logger from the ground) never arrives."""
    keys = secured_sim_router
    prism = ENC.encode(PrismPosition(stamp_ns=1, seq=0, clock="sim", position=Vec3(1.0, 0.0, 0.3),
                                     east=1.0, north=0.0, height=0.3, lock="locked", rc=0, sigma=0.003,
                                     latency_ns=0, instrument_ms=0))
    got: dict[str, list] = {"prism": [], "faults": []}
    with Bus(BusConfig(zenoh_config=str(keys.configs["logger"])), "logger") as reader:
        reader.subscribe_raw(reader.keys.groundtruth_prism, lambda p, k: got["prism"].append(p))
        reader.subscribe(reader.keys.fault_all, Fault, lambda m, k: got["faults"].append((k, m.service)))
        for who in ("ground", "groundtruth"):
            with Bus(BusConfig(zenoh_config=str(keys.configs[who])), who) as session:
                pub = session.publisher(session.keys.groundtruth_prism, reliable_block=True)
                time.sleep(0.2)
                for _ in range(20):
                    pub.put_raw(prism)
        with Bus(BusConfig(zenoh_config=str(keys.configs["ground"])), "logger") as ground_logger:
            time.sleep(0.2)
            ground_logger.fault("log_hole", "a fault of the ground's logger", force=True)
            spoof = ground_logger.publisher(ground_logger.keys.fault("logger"), reliable_block=True)
            time.sleep(0.2)
            spoof.put(Fault(stamp_ns=1, seq=0, service="logger", code="io_error", reason="spoofed",
                            key="", count=1))
        assert wait_until(lambda: len(got["prism"]) >= 20 and got["faults"], timeout=5)
        time.sleep(0.5)
    assert len(got["prism"]) == 20  # the groundtruth identity's only
    assert got["faults"] == [("rover/ex1/fault/ground", "logger")]


def test_each_identity_holds_only_its_own_token_and_the_router_refuses_the_others(secured_sim_router):
    """A liveliness watcher on the secured router sees the ground's services under their
    identity's token (alive/ground), and never the tokens the ground (alive/logger,
    alive/viz, alive/plant) or the controller (alive/sensors) declare in another's name: the
    plant waits for alive/logger, and a ground that could hold it would start a run with no
    logger on the rover."""
    keys = secured_sim_router
    seen: set[str] = set()
    with Bus(BusConfig(zenoh_config=str(keys.configs["logger"])), "watch") as watcher:
        watcher.watch_alive(lambda name, up: seen.add(name) if up else None)
        sessions = [zenoh.open(zenoh.Config.from_file(str(keys.configs[who]))) for who in ("ground", "controller")]
        try:
            ground, controller = sessions
            tokens = [ground.liveliness().declare_token(watcher.keys.alive(name)) for name in ("logger", "viz", "plant")]
            tokens.append(controller.liveliness().declare_token(watcher.keys.alive("sensors")))
            with Bus(BusConfig(zenoh_config=str(keys.configs["ground"])), "logger") as ground_logger:
                ground_logger.alive()
                assert ground_logger.token_key == "rover/ex1/alive/ground"
                assert wait_until(lambda: "ground" in seen, timeout=10), seen
                time.sleep(0.5)  # the refused tokens would have come by now
            for token in tokens:
                token.undeclare()
        finally:
            for session in sessions:
                session.close()
    assert seen == {"router", "ground"}


def test_rover_up_runs_the_whole_simulation_on_the_secured_configs(sim_keys, tmp_path):
    """`rover up --zenoh-config DIR` (keys of `--for sim`): router, logger, sensors,
    groundtruth, controller and plant each on its identity; the run's log holds the commands,
    the truth and the prism track (the groundtruth identity may publish it)."""
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--zenoh-config", str(sim_keys.directory),
         "--distance", "0.5", "--no-viz", "--runs-dir", str(tmp_path), "--run-name", "secure"],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "lost on the way" in result.stdout
    from services.logger.mcaplog import read_log
    counts: dict[str, int] = {}
    for m in read_log(tmp_path / "secure" / "run.mcap"):
        counts[m.key] = counts.get(m.key, 0) + (m.message is not None)
    assert counts.get("rover/ex1/cmd/wheels", 0) >= 20 and counts.get("rover/ex1/truth", 0) >= 100
    assert counts.get("rover/ex1/imu", 0) >= 100 and counts.get("rover/ex1/state/wheels", 0) >= 10
    assert counts.get("rover/ex1/groundtruth/prism", 0) >= 5
    # the lockstep peers would talk past the router's rules: refused, naming the option
    refused = subprocess.run([sys.executable, "-m", "services.cli", "up", "--zenoh-config",
                              str(sim_keys.directory), "--mode", "lockstep"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--zenoh-config" in refused.stderr and "Traceback" not in refused.stderr


def test_every_shipped_config_and_the_default_bus_cap_the_message_size(keys):
    from services.config import CONFIG_DIR

    shipped = sorted((CONFIG_DIR / "zenoh").glob("*.json5"))
    assert shipped
    configs = [zenoh.Config.from_file(str(path)) for path in [*shipped, *keys.configs.values()]]
    configs.append(BusConfig().zenoh())
    for cfg in configs:
        filters = json.loads(cfg.get_json("low_pass_filter"))
        caps = [f["size_limit"] for f in filters if f["key_exprs"] == ["**"] and "put" in f["messages"]
                and f["flows"] == ["ingress"]]
        assert caps and max(caps) <= MAX_MESSAGE_BYTES, filters
        assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) <= MAX_MESSAGE_BYTES
        assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False


def test_a_logger_refused_by_the_secured_router_says_tls_and_leaves_no_empty_log(
        secured_router, procs, tmp_path, tmp_path_factory):
    """A certificate of another CA: the join fails; the hint names the certificates (not a
    missing router) and no 0-byte log is left."""
    keys = secured_router
    other = init_keys(tmp_path_factory.mktemp("other-logger") / "ca", keys.rover_endpoint, target="rover")

    def other_ca(cfg):
        tls = cfg["transport"]["link"]["tls"]
        tls["connect_private_key"] = str(other.directory / "logger-key.pem")
        tls["connect_certificate"] = str(other.directory / "logger.pem")

    config = variant(keys, tmp_path, "logger", other_ca)
    log = tmp_path / "run.mcap"
    result = subprocess.run([sys.executable, "-m", "services.cli", "logger", "--out", str(log),
                             "--zenoh-config", config], capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "certificates" in lines[0] and "docs/security.md" in lines[0], lines
    assert "start one with `rover router`" not in lines[0]
    assert not log.exists()
