"""MAVLink endpoint URLs, in the spellings MAVSDK and MAVProxy users already type.

Accepted forms (``HOST`` may be a name, an IPv4 address or a bracketed IPv6 address)::

    udpin://HOST:PORT      bind HOST:PORT and listen; answer every peer that has sent to us
    udp://HOST:PORT        MAVSDK's older spelling of udpin
    udpout://HOST:PORT     send to HOST:PORT from an ephemeral port; replies are received
    tcp://HOST:PORT        TCP client (also tcpout://, MAVSDK 2's spelling)
    tcpin://HOST:PORT      TCP server accepting one or more clients
    serial:///dev/ttyX[:BAUD]   serial device, BAUD defaults to 57600 (also serial://COM3:BAUD)

MAVProxy's single-colon forms (``udpin:0.0.0.0:14550``, ``tcp:127.0.0.1:5760``) are accepted
too. An empty host (``udpin://:14540``) means loopback, 127.0.0.1 — unlike MAVSDK, where it
means every interface: listening on the network must be asked for explicitly
(``udpin://0.0.0.0:14540``). Port 0 is allowed for ``udpin``/``tcpin`` (the OS picks a free
port, which tests use); senders need a real port 1..65535.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Literal

from companion.params import ConfigError

EndpointKind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]

ACCEPTED_FORMS = (
    "udpin://HOST:PORT, udp://HOST:PORT (= udpin), udpout://HOST:PORT, tcp://HOST:PORT "
    "(or tcpout://), tcpin://HOST:PORT, serial:///dev/ttyX[:BAUD]"
)
DEFAULT_HOST = "127.0.0.1"
DEFAULT_BAUD = 57600
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})

# scheme -> kind; aliases fold into the five kinds the transports know
_SCHEMES: dict[str, EndpointKind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpout": "tcp",
    "tcpin": "tcpin",
    "serial": "serial",
}
_LISTENING: frozenset[str] = frozenset({"udpin", "tcpin"})
_HOSTNAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,252})$")


@dataclass(frozen=True, slots=True)
class Endpoint:
    """One MAVLink link end point.

    Network kinds fill ``host`` and ``port`` (``device`` is None, ``baud`` 0); ``serial`` fills
    ``device`` and ``baud`` (bit/s; ``host`` is "" and ``port`` 0). Construct with
    :func:`parse_endpoint` or directly; ``str(endpoint)`` gives the canonical URL.
    """

    kind: EndpointKind
    host: str = ""
    port: int = 0
    device: str | None = None
    baud: int = 0

    @property
    def url(self) -> str:
        """Canonical URL, e.g. ``udpin://127.0.0.1:14540`` or ``serial:///dev/ttyS0:921600``."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}://{host}:{self.port}"

    @property
    def listens(self) -> bool:
        """True for the kinds that bind a local address (udpin, tcpin)."""
        return self.kind in _LISTENING

    @property
    def is_loopback(self) -> bool:
        """True when a network endpoint stays on this machine (always False for serial)."""
        return self.kind != "serial" and self.host in LOOPBACK_HOSTS

    def __str__(self) -> str:
        return self.url


def _fail(url: str, reason: str) -> ConfigError:
    return ConfigError(f"MAVLink endpoint {url!r}: {reason}; accepted forms: {ACCEPTED_FORMS}")


def _parse_port(url: str, text: str, kind: str) -> int:
    if not text.isdigit():
        raise _fail(url, f"port {text!r} is not a number" if text else "missing port")
    port = int(text)
    low = 0 if kind in _LISTENING else 1
    if not (low <= port <= 65535):
        raise _fail(url, f"port {port} out of range [{low}, 65535]")
    return port


def _parse_host(url: str, text: str) -> str:
    if text.startswith("["):
        if not text.endswith("]"):
            raise _fail(url, f"unterminated IPv6 address {text!r}")
        try:
            return str(ipaddress.IPv6Address(text[1:-1]))
        except ValueError:
            raise _fail(url, f"invalid IPv6 address {text!r}") from None
    if text == "":
        return DEFAULT_HOST
    if not _HOSTNAME.match(text):
        raise _fail(url, f"invalid host {text!r}")
    return text


def parse_endpoint(url: str) -> Endpoint:
    """Parse an endpoint URL (forms in the module docstring) into an :class:`Endpoint`.

    Raises ConfigError (a ValueError) quoting the URL, the reason and the accepted forms.
    """
    if not isinstance(url, str):
        raise ConfigError(f"MAVLink endpoint must be a string, got {url!r}")
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    kind = _SCHEMES.get(scheme.lower()) if sep else None
    if kind is None:
        raise _fail(url, f"unknown scheme {scheme!r}" if sep else "missing scheme")
    if rest.startswith("//"):
        rest = rest[2:]

    if kind == "serial":
        # the device may itself contain ':' only on exotic systems; the baud is the last part
        device, colon, baud_text = rest.rpartition(":")
        if not colon or not baud_text.isdigit():
            device, baud_text = rest, ""
        if not device:
            raise _fail(url, "missing serial device")
        baud = int(baud_text) if baud_text else DEFAULT_BAUD
        if baud <= 0:
            raise _fail(url, f"baud rate {baud} must be positive")
        return Endpoint(kind, device=device, baud=baud)

    if rest.startswith("["):
        close = rest.find("]")
        host_text, after = (rest[: close + 1], rest[close + 1 :]) if close >= 0 else (rest, "")
        if not after.startswith(":"):
            raise _fail(url, "missing port")
        port_text = after[1:]
    else:
        host_text, colon, port_text = rest.rpartition(":")
        if not colon:
            raise _fail(url, "missing port")
        if ":" in host_text:
            raise _fail(url, "IPv6 addresses must be bracketed, e.g. udpin://[::1]:14550")
    host = _parse_host(url, host_text)
    port = _parse_port(url, port_text, kind)
    return Endpoint(kind, host=host, port=port)
