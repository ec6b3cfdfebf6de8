"""`sguide router`: a Zenoh router opened from Python (no external binary).

Services on one machine connect to it as clients; across machines, routers mesh by
listing each other in ``connect`` (see deploy/zenoh/). Multicast scouting is off unless
configured: every link is an explicit endpoint. Runs until SIGINT / SIGTERM, then closes
the session and exits 0. Under systemd (``Type=notify``) it says when it is ready and pings
the watchdog from its main loop (services/sdnotify.py).
"""

from __future__ import annotations

import argparse
import socket
import sys
import time

import zenoh

from sguide.common.config import ConfigError, load_config
from sguide.common.processes import install_shutdown
from sguide.common.transport.bus import load_zenoh_file, zenoh_config
from sguide.services import sdnotify


def _host_port(endpoint: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of an endpoint such as tcp/machine-a:7447 or tls/[::1]:7447
    (its ?config and #metadata parts ignored); None if it has no host:port."""
    proto, _, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return proto, host.strip("[]"), int(port)


def _addresses(host: str) -> set[str]:
    """The IP addresses `host` resolves to (none if it does not resolve)."""
    try:
        return {info[4][0] for info in socket.getaddrinfo(host, None)}
    except (OSError, UnicodeError):
        return set()


def _is_local(address: str) -> bool:
    """Whether `address` is one of this machine's own (a socket can be bound to it)."""
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((address, 0))
        return True
    except OSError:
        return False


def own_endpoints(listen: list[str], connect: list[str]) -> list[str]:
    """The `connect` endpoints that are this router's own `listen` endpoints: the same
    protocol and port at an address that resolves to the listened one (or, for a router
    listening on 0.0.0.0 / [::], to any address of this machine)."""
    own = []
    for target in connect:
        to = _host_port(target)
        for endpoint in listen:
            at = _host_port(endpoint)
            if to is None or at is None or to[0] != at[0] or to[2] != at[2]:
                continue
            targets = _addresses(to[1])
            if at[1] in ("0.0.0.0", "::"):
                same = any(_is_local(a) for a in targets)
            else:
                same = bool(targets & _addresses(at[1]))
            if target == endpoint or same:
                own.append(target)
                break
    return own


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide router",
        description="Run a Zenoh router (mode router, explicit endpoints, multicast scouting off).",
    )
    p.add_argument("--config", help="run config TOML; its [router] table sets listen/connect")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; replaces router.listen)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to mesh with (repeatable; replaces router.connect)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override, e.g. router.multicast_scouting=true",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh router config (JSON5) whose auth, access control and TLS settings apply "
        "(e.g. runs/<run-id>/secrets/router.json5 of `sguide up --secure`, or "
        "deploy/zenoh/router-secure.json5); endpoints and scouting still come from here",
    )
    return p


class MeshReport:
    """Prints which routers this one is linked with whenever that changes, so that a mesh
    that broke (a link down, the other machine's router stopped) and came back shows in
    the router's own log, with the time."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.linked: set[str] = set()

    def check(self) -> None:
        now = {str(z) for z in self.session.info.routers_zid()}
        if now == self.linked:
            return
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        for zid in sorted(now - self.linked):
            print(f"sguide router: {stamp} linked with router {zid}", flush=True)
        for zid in sorted(self.linked - now):
            print(f"sguide router: {stamp} lost router {zid}", flush=True)
        self.linked = now


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Zenoh's own errors (a refused handshake, a routing fault) on stderr; RUST_LOG overrides.
    zenoh.init_log_from_env_or("error")
    stop = install_shutdown()  # first: a stop while it starts still ends it with exit code 0
    try:
        cfg = load_config(args.config, args.set).router
    except ConfigError as e:
        print(f"sguide router: {e}", file=sys.stderr)
        return 2
    listen = args.listen if args.listen else list(cfg.listen)
    connect = args.connect if args.connect else list(cfg.connect)
    if not listen:
        print("sguide router: no listen endpoint (router.listen or --listen)", file=sys.stderr)
        return 2
    own = own_endpoints(listen, connect)
    if own:  # zenoh would link the router to itself, not to the router meant
        print(
            f"sguide router: router.connect / --connect lists this router's own endpoint "
            f"{', '.join(own)} (it listens on {', '.join(listen)}); connect lists the other "
            f"machines' routers",
            file=sys.stderr,
        )
        return 2
    try:
        base = load_zenoh_file(args.zenoh_config, "router config") if args.zenoh_config else None
        zcfg = zenoh_config(
            "router",
            connect=connect,
            listen=listen,
            multicast_scouting=cfg.multicast_scouting,
            connect_timeout_ms=cfg.connect_timeout_ms,
            base=base,
        )
        session = zenoh.open(zcfg)
    except (ValueError, zenoh.ZError) as e:
        print(f"sguide router: cannot open the router: {e}", file=sys.stderr)
        return 1
    try:
        print(f"sguide router: zid {session.zid()}", flush=True)
        print(f"sguide router: listening on {', '.join(listen)}", flush=True)
        if args.zenoh_config:
            print(
                f"sguide router: auth / access control / TLS from {args.zenoh_config}", flush=True
            )
        if connect:
            print(f"sguide router: meshing with {', '.join(connect)}", flush=True)
        print("sguide router: ready", flush=True)
        notifier = sdnotify.notifier()
        notifier.ready()  # systemd (Type=notify); its watchdog pings come from this loop
        mesh = MeshReport(session)
        while not stop.wait(0.5):
            notifier.ping()
            mesh.check()
        notifier.stopping()
    finally:
        session.close()
    print("sguide router: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
