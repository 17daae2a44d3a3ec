"""Destinations of the live streams: one ``HOST[:PORT]`` parser and one UDP sender for every protocol.

``parse_host_port`` is the only reader of a destination (``--vmc``, ``--livelink`` and export's
replay targets). It accepts:

- ``HOST`` or ``HOST:PORT`` where HOST is an IPv4 address (``127.0.0.1``) or a DNS name
  (``localhost``, ``studio-pc.local``: labels of letters, digits and hyphens, at most 63
  characters a label, 253 in all);
- a bare IPv6 address (``::1``, ``fe80::1%eth0``): it takes the default port, because its own
  colons leave no place for one;
- ``[IPv6]`` or ``[IPv6]:PORT``.

PORT is 1 to 5 ASCII digits, 1..65535: no sign, no underscore (``int`` would take ``3_9539``),
no spaces. Anything else raises ``DestinationError`` naming the option and what is wrong.

``UdpTarget`` resolves the destination once and sends datagrams to it; a datagram the kernel
refuses (no route, broadcast without permission, an interface gone) is counted and logged and
``send`` returns False, so callers never report it as sent.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import socket
from typing import Any

from torchface.errors import TorchfaceError

log = logging.getLogger(__name__)

MAX_HOST_CHARS = 253  # a DNS name's limit (RFC 1035), also far above any IP literal
_LABEL = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")
_PORT = re.compile(r"^[0-9]{1,5}$")  # ASCII only: str.isdigit and int() take other digits


class DestinationError(TorchfaceError):
    """A stream destination (``HOST[:PORT]``) that cannot be used; the message names the option."""


def _check_port(port_s: str, where: str) -> int:
    if not _PORT.match(port_s):
        raise DestinationError(f"{where}: port {port_s!r} is not a number of 1 to 5 digits")
    port = int(port_s)
    if not 0 < port < 65536:
        raise DestinationError(f"{where}: port {port} outside 1..65535")
    return port


def _check_ipv6(host: str, where: str) -> str:
    try:
        ipaddress.IPv6Address(host)
    except ValueError as e:
        raise DestinationError(f"{where}: {host!r} is not an IPv6 address ({e})") from None
    return host


def _check_host(host: str, where: str, example: str) -> str:
    if not host:
        raise DestinationError(f"{where}: no host; expected HOST[:PORT], e.g. {example}")
    if len(host) > MAX_HOST_CHARS:
        raise DestinationError(f"{where}: host is {len(host)} characters, more than {MAX_HOST_CHARS}")
    if re.fullmatch(r"[0-9.]+", host):  # all digits and dots: it can only mean an IPv4 address
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise DestinationError(f"{where}: {host!r} is not an IPv4 address") from None
        return host
    labels = host[:-1].split(".") if host.endswith(".") else host.split(".")
    bad = next((lab for lab in labels if not _LABEL.match(lab)), None)
    if bad is not None:
        raise DestinationError(
            f"{where}: {host!r} is not a host name (label {bad!r}: letters, digits and inner "
            "hyphens, 1 to 63 characters)"
        )
    return host


def parse_host_port(text: str, default_port: int, option: str = "destination") -> tuple[str, int]:
    """``"HOST[:PORT]"`` -> ``(host, port)`` (accepted forms: module docstring).

    option: the command-line option or field the text came from, for the error message.

    >>> parse_host_port("localhost:39540", 39539), parse_host_port("10.0.0.2", 39539)
    (('localhost', 39540), ('10.0.0.2', 39539))
    >>> parse_host_port("::1", 11111), parse_host_port("[::1]:11112", 11111)
    (('::1', 11111), ('::1', 11112))
    """
    text = str(text)
    where = f"{option} {text[:80]!r}{'...' if len(text) > 80 else ''}"
    example = f"127.0.0.1:{default_port}"
    if not text or text != text.strip() or any(c.isspace() for c in text):
        raise DestinationError(f"{where}: expected HOST[:PORT] without spaces, e.g. {example}")
    if len(text) > MAX_HOST_CHARS + 8:  # "[" host "]:" 5 digits
        raise DestinationError(f"{where}: {len(text)} characters, more than a host and port can be")
    if text.startswith("["):
        m = re.fullmatch(r"\[([^\]]*)\](?::(.*))?", text)
        if m is None:
            raise DestinationError(f"{where}: expected [IPv6] or [IPv6]:PORT, e.g. [::1]:{default_port}")
        host = _check_ipv6(m.group(1), where)
        port = default_port if m.group(2) is None else _check_port(m.group(2), where)
        return host, port
    if text.count(":") >= 2:  # a bare IPv6 address: its colons leave no room for a port
        return _check_ipv6(text, where), default_port
    host, sep, port_s = text.partition(":")
    host = _check_host(host, where, example)
    return host, (_check_port(port_s, where) if sep else default_port)


class UdpTarget:
    """A UDP socket bound to one resolved destination; ``send`` reports what the kernel took.

    what: the protocol's name, for messages (``"VMC"``, ``"Live Link"``)

    ``sent`` counts the datagrams the kernel accepted, ``errors`` those it refused;
    ``last_error`` is the refusal's text. A refusal is logged the first time and every 100th,
    so a dead link does not flood the log at 30 frames a second.
    """

    def __init__(self, host: str, port: int, what: str) -> None:
        if not 0 < int(port) < 65536:
            raise DestinationError(f"{what} port: expected 1..65535, got {port}")
        self.host, self.port, self.what = str(host), int(port), what
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        except (OSError, UnicodeError) as e:
            raise DestinationError(f"{what} destination {self.label}: cannot resolve ({e})") from None
        family, _, _, _, addr = infos[0]
        self.addr: Any = addr
        self._sock: socket.socket | None = socket.socket(family, socket.SOCK_DGRAM)
        self._connected = False
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None

    @property
    def label(self) -> str:
        """``host:port``, with the IPv6 host in brackets."""
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    @property
    def closed(self) -> bool:
        return self._sock is None

    def send(self, datagram: bytes) -> bool:
        """Send one datagram; False (counted, logged) if the kernel refused it or took part of it."""
        if self._sock is None:
            raise DestinationError(f"{self.what} sender to {self.label} is closed")
        try:
            if not self._connected:
                # connected, the kernel binds the socket to the address that reaches the receiver
                # (127.0.0.1 for a local one) and drops datagrams from anyone else; a socket that
                # only sendto()s is bound to every interface, open to the network. A destination
                # refused now (no route yet) is tried again with the next datagram
                self._sock.connect(self.addr)
                self._connected = True
            try:
                n = self._sock.send(datagram)
            except ConnectionRefusedError:
                # an earlier datagram's "port unreachable" (no receiver listening then), reported
                # on this send, which it cancelled: send again, as if unconnected (never told)
                n = self._sock.send(datagram)
        except OSError as e:
            return self._refused(str(e))
        if n != len(datagram):  # UDP sends all or nothing; checked all the same, as Unreal does
            return self._refused(f"sent {n} of {len(datagram)} bytes")
        self.sent += 1
        return True

    def _refused(self, why: str) -> bool:
        self.errors += 1
        self.last_error = why
        if self.errors % 100 == 1:
            log.warning("%s: sending to %s failed (%s); %d failure(s) so far", self.what, self.label, why,
                        self.errors)  # fmt: skip
        return False

    def close(self) -> None:
        """Close the socket (idempotent)."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
