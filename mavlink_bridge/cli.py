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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from companion.params import ConfigError
from mavlink_bridge.sched import add_rt_arguments, apply_rt_priority, freeze_startup_objects
from mavlink_bridge.signing import SigningConfig, SourceAllowList
from mavlink_bridge.transport import LinkImpairment, Transport, TransportError, open_transport
from mavlink_bridge.urls import parse_endpoint

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
_KEY_ENV = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,127}$")
_HEX_KEY = re.compile(r"^(0[xX])?[0-9A-Fa-f]{64}$")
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


# -- security options, shared by sitl-plant, companion and mavlink-bridge --------------------


@dataclass(frozen=True, slots=True)
class Security:
    """What the security options ask for: ``signing`` (None: frames neither signed nor
    checked) and ``allow_sources`` (None: commands from any system id)."""

    signing: SigningConfig | None = None
    allow_sources: SourceAllowList | None = None


def add_security_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """``--signing-key-file`` / ``--signing-key-env`` (never the key itself on the command
    line, where ``ps`` and the shell history show it), ``--require-signing``,
    ``--allow-sysid``. ``what``: the links they apply to, for the help."""
    g = p.add_argument_group("security", f"MAVLink 2 signing and a command allow-list ({what})")
    keys = g.add_mutually_exclusive_group()
    keys.add_argument("--signing-key-file", metavar="PATH", default=None,
                      help="sign every frame sent with the 32-byte key in PATH (32 raw bytes "
                           "or 64 hex digits) and reject frames with a wrong signature")
    keys.add_argument("--signing-key-env", metavar="NAME", default=None,
                      help="the same, key (64 hex digits) from the environment variable NAME")
    g.add_argument("--require-signing", action="store_true",
                   help="also reject unsigned frames and replays (needs a key)")
    g.add_argument("--allow-sysid", metavar="ID,ID", default=None,
                   help="accept commands (COMMAND_*, SET_*, PARAM_SET, mission writes, …) only "
                        "from these system ids, e.g. 1,255; telemetry from anyone still passes")


def security_from_args(args: argparse.Namespace, *, link_id: int = 0) -> Security:
    """The :class:`Security` of parsed arguments (:func:`add_security_arguments`); ConfigError
    naming the option on a bad key, variable name or id list."""
    signing: SigningConfig | None = None
    name = args.signing_key_env
    if name is not None and (not _KEY_ENV.match(name) or _HEX_KEY.match(name)):
        # never echoed: it may be the key itself
        raise ConfigError("--signing-key-env: expects the name of an environment variable "
                          "(letters, digits, _) holding the key, not a key")
    if args.signing_key_file is not None:
        signing = SigningConfig.from_file(args.signing_key_file, link_id=link_id,
                                          require=args.require_signing)
    elif args.signing_key_env is not None:
        signing = SigningConfig.from_env(args.signing_key_env, link_id=link_id,
                                         require=args.require_signing)
    elif args.require_signing:
        raise ConfigError("--require-signing needs --signing-key-file or --signing-key-env")
    allow = (SourceAllowList.parse(args.allow_sysid, "--allow-sysid")
             if args.allow_sysid is not None else None)
    return Security(signing, allow)


def describe_security(sec: Security) -> str:
    """One phrase for the start-up log line (never the key)."""
    parts = []
    if sec.signing is not None:
        parts.append(("signing required" if sec.signing.require else "signing")
                     + f" ({sec.signing.source})")
    if sec.allow_sources is not None:
        parts.append("commands from system(s) "
                     + ",".join(str(i) for i in sorted(sec.allow_sources.system_ids)))
    return ", ".join(parts) if parts else "no signing, commands from anyone"


def security_counters(name: str, stats: Any) -> str:
    """The rejection counters of one connection's ``stats`` (ConnectionStats) as a log line:
    ``NAME: signing: 120 signed in, rejected 3 (unsigned 2, bad signature 1, replayed 0);
    allow-list dropped 4 (system 42: 4)``."""
    sg = stats.signing
    out = (f"{name}: signing: {sg.signed_in} signed in, {sg.unsigned_in} unsigned accepted, "
           f"rejected {sg.rejected} (unsigned {sg.unsigned}, bad signature "
           f"{sg.bad_signature}, replayed {sg.replayed})")
    filtered = stats.filtered
    n = sum(filtered.values())
    out += f"; allow-list dropped {n}"
    if n:
        out += " (" + ", ".join(f"system {k}: {v}" for k, v in sorted(filtered.items())) + ")"
    return out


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
    add_security_arguments(p, "checked on every link's input; frames are forwarded with "
                              "their signatures untouched")
    add_rt_arguments(p)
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
        RouterSnapshot,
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
        sec = security_from_args(args)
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
            # With a key, input is verified (a bad or, if required, missing signature or a
            # replay: dropped, not forwarded); what passes is forwarded as received, its
            # signature untouched (the bridge never re-signs: it sends nothing of its own).
            conns.append((spec.name, MavConnection(transport, system_id=0, component_id=0,
                                                   dialect=dialect, clock=clock,
                                                   accept_unknown=True, signing=sec.signing,
                                                   allow_sources=sec.allow_sources,
                                                   log=_log)))
        router = Router(conns, dedup_window_s=args.dedup_window_ms * 1e-3,
                        unknown_target=args.unknown_target, clock=clock,
                        urls={s.name: s.url for s in specs})
        # last: a refusal leaves nothing changed
        sched = apply_rt_priority(args.rt_priority, cpus=args.cpus)
    except (ConfigError, TransportError) as exc:
        for t in transports:
            t.close()
        _log(f"mavlink-bridge: {exc}")
        return 2

    stopping = {"flag": False}

    def _stop(signum: int, _frame: object) -> None:
        stopping["flag"] = True

    # The statistics go out on a thread of their own, as the plant's logs do: the atomic
    # write ends in an fsync, which took 1.3-5.6 ms on this project's machines and, in the
    # routing loop, held the frames of a 250 Hz loop past their step every 5 s
    # (docs/performance.md, "Session 15"). The loop only takes the snapshot (~0.2 ms).
    reporter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bridge-stats")

    def _write_report(snap: RouterSnapshot, final: bool) -> None:
        try:
            if args.stats_interval > 0 or final:
                print(format_snapshot(snap), flush=True)
            if args.stats_file:
                write_json_atomic(args.stats_file, snap.to_json())
        except OSError as exc:
            _log(f"mavlink-bridge: cannot write {args.stats_file or 'statistics'}: {exc}")
        except Exception as exc:  # off the loop, nobody else would see it: said, not lost
            _log(f"mavlink-bridge: statistics not written: {exc!r}")

    def _report(final: bool) -> None:
        reporter.submit(_write_report, router.snapshot(), final)

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    _log("mavlink-bridge: " + ", ".join(
        f"{s.name}={s.url}" + _bound(t) + ("" if s.impairment == LinkImpairment() else
                                           " (impaired)")
        for s, t in zip(specs, transports, strict=True)) + "; " + describe_security(sec)
        + "; " + sched)
    end = clock() + args.duration if args.duration is not None else float("inf")
    interval = args.stats_interval if args.stats_interval > 0 else float("inf")
    next_report = clock() + interval
    reporter.submit(int)  # the thread starts now, not in the loop at the first report
    freeze_startup_objects()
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
        reporter.shutdown(wait=True)  # every report written before "stopped"
        if sec.signing is not None or sec.allow_sources is not None:
            for name, conn in conns:
                _log(security_counters(f"mavlink-bridge: {name}", conn.stats))
        router.close()
        for s, h in old.items():
            signal.signal(s, h)
    _log("mavlink-bridge: stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
