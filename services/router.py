"""`rover router`: a Zenoh router as a Python process.

It forwards every put with congestion control DROP (services.bus.router_qos: a slow or
unreachable reader never stalls the rover's loop). ``--ground-view-hz HZ --ground-interface
IFACE`` make it the router of a rover-side recording (docs/field.md): the rover's streams
leave through IFACE (the radio) at most HZ times a second, loopback keeps the full rate.
It watches the liveliness tokens of ``--rover-id``'s services: a service whose token goes
without a goodbye (killed, frozen past its lease, its link lost) is a ``peer_lost`` fault on
``rover/<id>/fault/router`` naming it, cleared when it is back (services.peers).
"""

from __future__ import annotations

import argparse

from schemas.keys import Keys
from services.bus import DEFAULT_ROUTER, run_router
from services.config import ConfigError

__all__ = ["configure", "main"]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER})")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file")
    parser.add_argument("--rover-id", default="ex1",
                        help="the <id> of rover/<id>/...: the router's token alive/router and the "
                             "tokens it watches (a peer_lost fault for one gone without a goodbye; default ex1)")
    parser.add_argument("--ground-view-hz", type=float, metavar="HZ",
                        help="downsample the rover's streams toward the ground to this rate "
                             "(a rover-side recording; needs --ground-interface)")
    parser.add_argument("--ground-interface", metavar="IFACE",
                        help="the network interface of the link to the ground (e.g. wlan0)")


def main(args: argparse.Namespace) -> int:
    try:
        Keys(args.rover_id)
    except ValueError as exc:
        raise ConfigError(f"command line: --rover-id: {exc}") from None
    view = None
    if (args.ground_view_hz is None) != (args.ground_interface is None):
        raise ConfigError("command line: --ground-view-hz and --ground-interface go together")
    if args.ground_view_hz is not None:
        if not 0 < args.ground_view_hz <= 1000:
            raise ConfigError(f"command line: --ground-view-hz {args.ground_view_hz:g}: must be in (0, 1000]")
        view = (args.ground_interface, args.ground_view_hz)
    run_router(args.listen or [], args.zenoh_config, ground_view=view, rover_id=args.rover_id)
    return 0
