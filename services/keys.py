"""`rover keys init DIR`: the certificates, logins and Zenoh configs of a secured rover.

Makes a certificate authority and, for every identity of the stack (the router and each
service), a certificate signed by it (ECDSA P-256, common name = the identity), a password,
and a ready Zenoh config ``DIR/<identity>.json5`` for ``--zenoh-config``:

- the router listens only on TLS with mutual authentication (a client needs a certificate of
  this CA) and a user/password login (``DIR/users.txt``); every link protocol but TLS is off;
- the identities are those of a real rover (``--for rover``: the bridge drives the motors)
  or of a simulation (``--for sim``: the plant is the rover); never both, so a real rover
  has no identity that may publish the simulated truth (which ``--pose truth`` follows),
  and ``state/wheels`` has one publisher and so one clock (the bridge's or the plant's);
- access control denies by default; it allows only the controller's identity to put on the
  command keys, only the sensors' on the IMU and F/T keys, only the plant on the truth key,
  the plant (sim) or the bridge (rover) on the state keys, only the groundtruth identity on
  the prism track, every identity on its own ``fault/<identity>`` key only and its own
  token ``alive/<identity>`` only, and every identity of this CA to read (the logger and the
  ground station among them). A subject is a certificate common name AND a login of the
  same name, so a stolen password without the key (or the reverse) gives nothing;
- the router never waits for a slow reader: every put it forwards is sent with congestion
  control DROP (:func:`services.bus.router_qos`), so a frozen or unreachable ground station
  loses its own messages and cannot stall the rover's loop;
- every config caps a message at :data:`services.bus.MAX_MESSAGE_BYTES` (dropped on arrival,
  not reassembled past that; shared memory off).

Nothing here opens a socket; docs/security.md says how to deploy and rotate the files.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from schemas.keys import Keys
from services.bus import IDENTITY_METADATA, MAX_MESSAGE_BYTES, TX_QUEUE, router_qos, size_cap_filter
from services.config import ConfigError

__all__ = ["configure", "main", "init_keys", "IDENTITIES", "TARGETS", "Identity", "access_control",
           "DEFAULT_ENDPOINT", "parse_endpoint"]

DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_DAYS = 1825  # five years: a field rover must not lock itself out; rotate with a new DIR
LEASE_MS = 1000  # as configs/zenoh/rover-router.json5: a frozen peer is noticed in about 1 s
# A connection attempt that gets no answer (a SYN lost in a radio outage) is given up after
# this long and retried, so a link that comes back is joined within about 1-2 s [ms]
OPEN_TIMEOUT_MS = 1000



@dataclass(frozen=True)
class Identity:
    """One login of the secured bus: who it is, what it may put, where it connects from.

    ``puts``: the :class:`~schemas.keys.Keys` properties (key names) it may put on besides
    its own fault key ``fault/<name>``; ``services``: the commands that run under it when
    they are not its name (each holds the token ``alive/<name>`` and puts its faults on
    ``fault/<name>``, services.bus); ``remote``: it connects from the ground station (to the
    router's external endpoint).
    """

    name: str
    what: str
    puts: tuple[str, ...] = ()
    services: tuple[str, ...] = ()
    remote: bool = False


IDENTITIES: dict[str, Identity] = {i.name: i for i in (
    Identity("controller", "rover controller", ("cmd_wheels", "controller_status")),
    Identity("sensors", "rover sensors (IMU and wheel F/T)", ("imu", "ft_all")),
    Identity("plant", "rover plant (the simulated rover)", ("truth", "state_wheels")),
    Identity("bridge", "rover bridge (the real rover's motors)", ("state_wheels",)),
    Identity("logger", "rover logger on the rover"),
    Identity("viz", "rover viz on the rover"),
    Identity("foxglove", "rover foxglove on the rover (the live Foxglove connection): reads only"),
    Identity("ground", "the ground station's rover logger, rover viz and rover tare: reads, "
             "and puts only tare requests", ("sensors_tare",),
             services=("logger", "viz", "tare"), remote=True),
    Identity("groundtruth", "the total station's rover groundtruth at the ground station",
             ("groundtruth_prism",), remote=True),
)}
# What runs where: a real rover's identities, or a simulation's (the plant instead of the bridge)
TARGETS: dict[str, tuple[str, ...]] = {
    "rover": ("controller", "sensors", "bridge", "logger", "viz", "foxglove", "ground", "groundtruth"),
    "sim": ("controller", "sensors", "plant", "logger", "viz", "foxglove", "ground", "groundtruth"),
}
ROUTER = "router"


def parse_endpoint(endpoint: str) -> tuple[str, int]:
    """``tls/HOST:PORT`` (HOST a name, an IPv4 address or ``[IPv6]``) -> (host, port)."""
    m = re.fullmatch(r"tls/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})", endpoint)
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ConfigError(f"command line: --router-endpoint {endpoint}: not a TLS endpoint "
                          "like tls/192.168.1.10:7447 or tls/rover.local:7447")
    return m.group(1).strip("[]"), int(m.group(2))


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _host_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _endpoint(host: str, port: int) -> str:
    return f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"


# -- access control -------------------------------------------------------------------------
def access_control(keys: Keys = Keys(), identities: dict[str, Identity] = IDENTITIES) -> dict:
    """The router's ``access_control`` section: deny by default, then the allows.

    Every identity may declare subscribers (data and liveliness) on ``rover/<id>/**`` and have
    puts, liveliness tokens, replies and subscriber declarations delivered to it (egress:
    without the last, a publisher never learns of the subscribers); it may put only on its
    ``puts`` and its own fault key (``fault/<name>``: never in another's name), and declare
    only its own liveliness token ``alive/<name>`` (never another's: the ground's logger
    cannot pose as the rover's, nor any identity as the router).
    """
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [keys.all]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "declare_subscriber", "liveliness_token", "reply"],
         "key_exprs": [keys.all]},
    ]
    subjects, policies = [], []
    for ident in identities.values():
        rules.append({"id": f"put-{ident.name}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"],
                      "key_exprs": [*(getattr(keys, k) for k in ident.puts), keys.fault(ident.name)]})
        rules.append({"id": f"alive-{ident.name}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [keys.alive(ident.name)]})
        # a certificate of this CA with this common name AND the login of the same name
        subjects.append({"id": ident.name, "cert_common_names": [ident.name], "usernames": [ident.name]})
        policies.append({"id": ident.name, "subjects": [ident.name],
                         "rules": ["read", "deliver", f"put-{ident.name}", f"alive-{ident.name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# -- certificates ---------------------------------------------------------------------------
def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rover-stack"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _make_ca(label: str, days: int, now: datetime.datetime):
    key = _key()
    name = _name(f"rover-stack CA {label}")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=True, crl_sign=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _make_leaf(ca_key, ca_cert, common_name: str, hosts: list[str], server: bool, days: int,
               now: datetime.datetime):
    """A certificate for ``common_name``; the router's (``server``) names ``hosts`` too."""
    key = _key()
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
    names = [x509.DNSName(common_name)] + [_host_name(h) for h in hosts]
    cert = (x509.CertificateBuilder().subject_name(_name(common_name))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False, crl_sign=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(list(dict.fromkeys(names))), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# -- configs --------------------------------------------------------------------------------
def _tls(directory: Path, name: str, side: str) -> dict:
    """The ``transport/link/tls`` section of ``name``: its key pair on ``side`` (listen or connect)."""
    return {"root_ca_certificate": str(directory / "ca.pem"),
            f"{side}_private_key": str(directory / f"{name}-key.pem"),
            f"{side}_certificate": str(directory / f"{name}.pem"),
            "enable_mtls": True, "verify_name_on_connect": True}


def router_config(directory: Path, listen: list[str], keys: Keys, identities: dict[str, Identity]) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"], "tx": {"lease": LEASE_MS, "queue": TX_QUEUE},
                     "rx": {"max_message_size": MAX_MESSAGE_BYTES}, "tls": _tls(directory, ROUTER, "listen")},
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"dictionary_file": str(directory / "users.txt")}},
        },
        "access_control": access_control(keys, identities),
        "low_pass_filter": size_cap_filter(),
        "qos": {"network": router_qos()},
    }


def client_config(directory: Path, name: str, password: str, connect: str) -> dict:
    return {
        "mode": "client",
        "metadata": {IDENTITY_METADATA: name},  # services.bus: its faults go on fault/<name>
        # after a router restart or a link outage, retry every 0.25-1 s (zenoh's default backs
        # off to 4 s), each attempt given up after OPEN_TIMEOUT_MS
        "connect": {"endpoints": [connect],
                    "retry": {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"], "tx": {"lease": LEASE_MS, "queue": TX_QUEUE},
                     "rx": {"max_message_size": MAX_MESSAGE_BYTES}, "tls": _tls(directory, name, "connect")},
            "unicast": {"open_timeout": OPEN_TIMEOUT_MS},
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"user": name, "password": password}},
        },
        "low_pass_filter": size_cap_filter(),
    }


def _write(path: Path, data: bytes, secret: bool) -> None:
    """Create ``path`` (never overwrite), readable by its owner only if ``secret``."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _json5(header: str, config: dict) -> bytes:
    lines = "".join(f"// {line}\n" for line in header.splitlines())
    return (lines + json.dumps(config, indent=2) + "\n").encode()


@dataclass(frozen=True)
class KeysResult:
    directory: Path
    configs: dict[str, Path]  # identity -> its Zenoh config
    target: str  # rover or sim (TARGETS)
    router_listen: list[str]
    rover_endpoint: str  # what the services on the rover connect to
    remote_endpoint: str  # what the ground station connects to


def init_keys(directory: str | Path, router_endpoint: str = DEFAULT_ENDPOINT,
              days: int = DEFAULT_DAYS, now: datetime.datetime | None = None,
              rover_id: str = "ex1", *, target: str) -> KeysResult:
    """Write the CA, one certificate, key and password per identity of ``target`` (a real
    ``rover``, or a ``sim``ulation: TARGETS), and the Zenoh configs.

    The router listens on ``router_endpoint`` and, if that is not on loopback, on
    ``tls/127.0.0.1:<port>`` as well: the services on the rover connect on loopback (the
    control loop never crosses the radio link), the ground station to ``router_endpoint``.
    ``directory`` must be empty or absent; nothing in it is ever overwritten. Paths inside
    the configs are absolute: move the directory, and run this again.
    """
    host, port = parse_endpoint(router_endpoint)
    if target not in TARGETS:
        raise ConfigError(f"command line: --for {target}: one of {', '.join(TARGETS)}")
    identities = {name: IDENTITIES[name] for name in TARGETS[target]}
    if days <= 0:
        raise ConfigError(f"command line: --days {days}: must be > 0")
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    if any(directory.iterdir()):
        raise ConfigError(f"{directory}: not empty; `rover keys init` writes a new CA into an "
                          "empty directory and never overwrites keys")
    now = now or datetime.datetime.now(datetime.timezone.utc)
    local = f"tls/127.0.0.1:{port}"
    remote = _endpoint(host, port)
    listen = [local] if _is_loopback(host) else [local, remote]
    hosts = list(dict.fromkeys(["localhost", "127.0.0.1", host]))

    ca_key, ca_cert = _make_ca(directory.name, days, now)
    _write(directory / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), secret=False)
    _write(directory / "ca-key.pem", _pem_key(ca_key), secret=True)
    for name in (ROUTER, *identities):
        key, cert = _make_leaf(ca_key, ca_cert, name, hosts if name == ROUTER else [],
                               name == ROUTER, days, now)
        _write(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), secret=False)
        _write(directory / f"{name}-key.pem", _pem_key(key), secret=True)

    passwords = {name: secrets.token_urlsafe(24) for name in identities}
    _write(directory / "users.txt", "".join(f"{n}:{p}\n" for n, p in passwords.items()).encode(),
           secret=True)
    configs = {ROUTER: directory / "router.json5"}
    _write(configs[ROUTER], _json5(
        f"The rover's Zenoh router (rover keys init): rover router --zenoh-config {configs[ROUTER]}\n"
        "TLS with client certificates of ca.pem, logins of users.txt, access control denying by default.",
        router_config(directory, listen, Keys(rover_id), identities)), secret=False)
    for name, ident in identities.items():
        connect = remote if ident.remote else local
        configs[name] = directory / f"{name}.json5"
        _write(configs[name], _json5(
            f"{ident.what}: --zenoh-config {configs[name]} (rover keys init)\n"
            f"Holds the password of the login '{name}': keep it readable by its owner only.",
            client_config(directory, name, passwords[name], connect)), secret=True)
    return KeysResult(directory, configs, target, listen, local, remote)


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    init = sub.add_parser("init", help="make a CA, a certificate and login per service, and their Zenoh configs")
    init.add_argument("dir", metavar="DIR", help="an empty (or new) directory")
    init.add_argument("--for", dest="target", choices=list(TARGETS), required=True,
                      help="rover: a real rover's identities (the bridge, no plant); sim: a "
                           "simulation's (the plant, no bridge), e.g. for rover up --zenoh-config DIR")
    init.add_argument("--router-endpoint", default=DEFAULT_ENDPOINT, metavar="tls/HOST:PORT",
                      help=f"where the ground station reaches the router (default {DEFAULT_ENDPOINT}); "
                           "the services on the rover always connect on tls/127.0.0.1:PORT")
    init.add_argument("--rover-id", default="ex1",
                      help="the <id> of rover/<id>/... the rules are for (default ex1)")
    init.add_argument("--days", type=int, default=DEFAULT_DAYS,
                      help=f"validity of the CA and the certificates [days] (default {DEFAULT_DAYS})")


def main(args: argparse.Namespace) -> int:
    try:
        Keys(args.rover_id)
    except ValueError as exc:
        raise ConfigError(f"command line: --rover-id: {exc}") from None
    result = init_keys(args.dir, args.router_endpoint, args.days, rover_id=args.rover_id,
                       target=args.target)
    names = TARGETS[args.target]
    print(f"keys for a {'real rover' if args.target == 'rover' else 'simulation'}: a CA, "
          f"{len(names) + 1} certificates and {len(names)} logins in "
          f"{result.directory}; the router listens on {', '.join(result.router_listen)}")
    print(f"  rover router --zenoh-config {result.configs[ROUTER]}")
    if args.target == "sim":
        print(f"  rover up --zenoh-config {result.directory}   (the whole simulation on these files)")
    for name in names:
        ident = IDENTITIES[name]
        where = result.remote_endpoint if ident.remote else result.rover_endpoint
        command = "|".join(ident.services) or name
        print(f"  rover {command} --zenoh-config {result.configs[name]}   ({ident.what}; connects to {where})")
    print("  ca-key.pem signs certificates: keep it off the rover; *-key.pem and *.json5 hold "
          "secrets (mode 0600); see docs/security.md")
    return 0


if __name__ == "__main__":
    from services.cli import main as cli_main
    sys.exit(cli_main(["keys", *sys.argv[1:]]))
