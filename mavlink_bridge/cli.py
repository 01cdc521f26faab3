"""`mavlink-bridge`: share one autopilot link with ground stations, MAVSDK and the companion.

Typical use, with the autopilot (or `sitl-plant --gcs udpout://127.0.0.1:14550`) sending to
14550::

    mavlink-bridge --autopilot udpin://127.0.0.1:14550 \\
        --endpoint gcs=udpout://127.0.0.1:14551 --endpoint companion=udpin://127.0.0.1:14541

Frames are forwarded unchanged by MAVLink's routing rules (see :mod:`mavlink_bridge.router`).
A ``udpin`` endpoint answers the clients that have sent to it (a client must speak first);
``udpout`` sends to a listener. Impairment options take ``P`` (every link) or ``NAME=P`` (one
link; repeatable, the per-link value wins) and act on what the bridge sends on that link.
Statistics go to stdout every ``--stats-interval`` s and, as JSON, to ``--stats-file``
(rewritten atomically). SIGINT/SIGTERM stop it (exit 0); bad arguments or an address in use
exit 2.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import time
from dataclasses import dataclass
from types import ModuleType

from companion.params import ConfigError
from mavlink_bridge.transport import LinkImpairment, Transport, TransportError, open_transport
from mavlink_bridge.urls import parse_endpoint

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
AUTOPILOT = "autopilot"
_DIALECTS = ("common", "all", "ardupilotmega", "development")


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """One link of the bridge as given on the command line."""

    name: str
    url: str
    impairment: LinkImpairment


def _endpoint(text: str) -> tuple[str, str]:
    name, sep, url = text.partition("=")
    if not sep or not _NAME.match(name):
        raise argparse.ArgumentTypeError(
            f"--endpoint {text!r}: expected NAME=URL with NAME a letter then up to 31 of "
            "[A-Za-z0-9_-], e.g. gcs=udpout://127.0.0.1:14551"
        )
    return name, url


def _per_link(option: str, values: list[str], names: list[str], low: float,
              high: float, scale: float) -> dict[str, float]:
    """Resolve ``P`` / ``NAME=P`` values of one option into {link name: value · scale}."""
    out: dict[str, float] = {}
    default: float | None = None
    for text in values:
        name, sep, number = text.rpartition("=")
        try:
            value = float(number)
        except ValueError:
            raise ConfigError(f"{option} {text!r}: {number!r} is not a number") from None
        if not (low <= value <= high):
            raise ConfigError(f"{option} {text!r}: {value:g} out of range [{low:g}, {high:g}]")
        if not sep:
            default = value
        elif name not in names:
            raise ConfigError(f"{option} {text!r}: no link named {name!r} (links: "
                              + ", ".join(names) + ")")
        else:
            out[name] = value * scale
    if default is not None:
        for name in names:
            out.setdefault(name, default * scale)
    return out


def link_specs(args: argparse.Namespace) -> list[LinkSpec]:
    """The links the arguments describe, autopilot first; raises ConfigError when invalid."""
    endpoints: list[tuple[str, str]] = args.endpoint or []
    if not endpoints:
        raise ConfigError("at least one --endpoint NAME=URL is needed (e.g. "
                          "--endpoint gcs=udpout://127.0.0.1:14551)")
    names = [AUTOPILOT] + [name for name, _ in endpoints]
    for name in names[1:]:
        if names.count(name) > 1:
            why = "is the autopilot link's" if name == AUTOPILOT else "is given twice"
            raise ConfigError(f"--endpoint {name}=...: the name {name!r} {why}")
    urls = [args.autopilot] + [url for _, url in endpoints]
    for name, url in zip(names, urls, strict=True):
        try:
            parse_endpoint(url)
        except ConfigError as exc:
            raise ConfigError(f"link {name}: {exc}") from None
    loss = _per_link("--loss", args.loss, names, 0.0, 1.0, 1.0)
    dup = _per_link("--duplicate", args.duplicate, names, 0.0, 1.0, 1.0)
    reorder = _per_link("--reorder", args.reorder, names, 0.0, 1.0, 1.0)
    latency = _per_link("--latency-ms", args.latency_ms, names, 0.0, 10_000.0, 1e-3)
    jitter = _per_link("--jitter-ms", args.jitter_ms, names, 0.0, 10_000.0, 1e-3)
    return [
        LinkSpec(name, url, LinkImpairment(
            loss=loss.get(name, 0.0), duplicate=dup.get(name, 0.0),
            reorder=reorder.get(name, 0.0), latency_s=latency.get(name, 0.0),
            jitter_s=jitter.get(name, 0.0)))
        for name, url in zip(names, urls, strict=True)
    ]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mavlink-bridge", description=__doc__.splitlines()[0],
        epilog="example: mavlink-bridge --autopilot udpin://127.0.0.1:14550 "
               "--endpoint gcs=udpout://127.0.0.1:14551 "
               "--endpoint companion=udpin://127.0.0.1:14541")
    p.add_argument("--autopilot", required=True, metavar="URL",
                   help="the autopilot link (udpin://, udpout://, tcp://, tcpin://, serial://)")
    p.add_argument("--endpoint", action="append", type=_endpoint, metavar="NAME=URL",
                   help="a client link (repeatable, at least one)")
    for option, what in (("--loss", "loss probability"), ("--duplicate", "duplicate probability"),
                         ("--reorder", "probability of a reordering delay (50 ms)"),
                         ("--latency-ms", "added latency, ms"),
                         ("--jitter-ms", "added uniform jitter, ms")):
        p.add_argument(option, action="append", default=[], metavar="[NAME=]X",
                       help=f"{what} on outgoing packets (all links, or NAME's)")
    p.add_argument("--seed", type=int, default=0, help="impairment seed (default 0)")
    p.add_argument("--stats-interval", type=float, default=5.0, metavar="S",
                   help="print statistics every S s (0: never; default 5)")
    p.add_argument("--stats-file", default=None, metavar="PATH",
                   help="write statistics as JSON (every interval and at exit)")
    p.add_argument("--dedup-window-ms", type=float, default=200.0, metavar="MS",
                   help="drop a frame seen in the last MS ms (0: off; default 200)")
    p.add_argument("--unknown-target", choices=("flood", "drop"), default="flood",
                   help="frames for a system never seen: to all links (default) or dropped")
    p.add_argument("--dialect", choices=_DIALECTS, default="common",
                   help="pymavlink v2.0 dialect used to check frames (default common)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S s (default: run until SIGINT/SIGTERM)")
    return p


def _dialect(name: str) -> ModuleType:
    import importlib

    return importlib.import_module(f"pymavlink.dialects.v20.{name}")


def _bound(transport: Transport) -> str:
    """" (bound HOST:PORT)" for a listening socket transport, so port 0 can be found."""
    inner = getattr(transport, "inner", transport)
    if not getattr(inner, "listen", False):
        return ""
    addr = getattr(inner, "local_address", None)
    return f" (bound {addr[0]}:{addr[1]})" if addr else ""


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # heavy imports after argument parsing: `--help` and usage errors stay fast
    from mavlink_bridge.connection import MavConnection
    from mavlink_bridge.router import (
        ImpairedTransport,
        Router,
        format_snapshot,
        link_seed,
        write_json_atomic,
    )

    try:
        specs = link_specs(args)
        if args.stats_interval < 0 or args.dedup_window_ms < 0:
            raise ConfigError("--stats-interval and --dedup-window-ms must be >= 0")
        if args.duration is not None and args.duration <= 0:
            raise ConfigError(f"--duration {args.duration:g} must be > 0")
        dialect = _dialect(args.dialect)
    except ConfigError as exc:
        _log(f"mavlink-bridge: {exc}")
        return 2
    clock = time.monotonic
    transports: list[Transport] = []
    try:
        conns = []
        for spec in specs:
            try:
                transport: Transport = open_transport(spec.url)
            except TransportError as exc:
                raise TransportError(f"link {spec.name} ({spec.url}): {exc}") from None
            transports.append(transport)
            if spec.impairment != LinkImpairment():
                transport = ImpairedTransport(transport, spec.impairment,
                                              seed=link_seed(args.seed, spec.name), clock=clock)
                transports[-1] = transport
            conns.append((spec.name, MavConnection(transport, system_id=0, component_id=0,
                                                   dialect=dialect, clock=clock,
                                                   accept_unknown=True)))
        router = Router(conns, dedup_window_s=args.dedup_window_ms * 1e-3,
                        unknown_target=args.unknown_target, clock=clock,
                        urls={s.name: s.url for s in specs})
    except (ConfigError, TransportError) as exc:
        for t in transports:
            t.close()
        _log(f"mavlink-bridge: {exc}")
        return 2

    stopping = {"flag": False}

    def _stop(signum: int, _frame: object) -> None:
        stopping["flag"] = True

    def _report(final: bool) -> None:
        snap = router.snapshot()
        if args.stats_interval > 0 or final:
            print(format_snapshot(snap), flush=True)
        if args.stats_file:
            try:
                write_json_atomic(args.stats_file, snap.to_json())
            except OSError as exc:
                _log(f"mavlink-bridge: cannot write {args.stats_file}: {exc}")

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    _log("mavlink-bridge: " + ", ".join(
        f"{s.name}={s.url}" + _bound(t) + ("" if s.impairment == LinkImpairment() else
                                           " (impaired)")
        for s, t in zip(specs, transports, strict=True)))
    end = clock() + args.duration if args.duration is not None else float("inf")
    interval = args.stats_interval if args.stats_interval > 0 else float("inf")
    next_report = clock() + interval
    try:
        while not stopping["flag"]:
            now = clock()
            if now >= end:
                break
            if now >= next_report:
                _report(False)
                next_report = now + interval
            router.step(min(0.1, end - now, max(next_report - now, 0.0)))
        _report(True)
    finally:
        router.close()
        for s, h in old.items():
            signal.signal(s, h)
    _log("mavlink-bridge: stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
