"""The one HOST[:PORT] parser of --vmc, --livelink and export's replay targets, and UdpTarget's
honest send count: a datagram the kernel refuses is a failure, never counted as sent."""

from __future__ import annotations

import socket

import pytest

from torchface.stream.net import DestinationError, UdpTarget, parse_host_port


@pytest.mark.parametrize(
    "text, expected",
    [
        ("127.0.0.1", ("127.0.0.1", 1234)),
        ("127.0.0.1:39539", ("127.0.0.1", 39539)),
        ("localhost:1", ("localhost", 1)),
        ("studio-pc.local:65535", ("studio-pc.local", 65535)),
        ("example.com.", ("example.com.", 1234)),
        ("::1", ("::1", 1234)),  # a bare IPv6 address takes the default port
        ("fe80::1%eth0", ("fe80::1%eth0", 1234)),
        ("[::1]", ("::1", 1234)),
        ("[::1]:39539", ("::1", 39539)),
        ("[2001:db8::7]:11111", ("2001:db8::7", 11111)),
        ("a" * 63 + "." + "b" * 63, ("a" * 63 + "." + "b" * 63, 1234)),
    ],
)
def test_accepted_destinations(text: str, expected: tuple[str, int]) -> None:
    assert parse_host_port(text, 1234, "--vmc") == expected


@pytest.mark.parametrize(
    "text, why",
    [
        ("", "no spaces|HOST"),
        (":9000", "no host"),
        ("h:", "port ''"),
        ("h:70000", "outside 1..65535"),
        ("h:0", "outside 1..65535"),
        ("h:3_9539", "not a number"),  # int() would read 39539
        ("h:+9000", "not a number"),
        ("h:９０００", "not a number"),  # full-width digits: int() reads them too
        ("h:123456", "not a number"),
        ("h: 9000", "spaces"),
        (" h:9000", "spaces"),
        ("h:90:00", "IPv6"),  # two colons and no brackets: only an IPv6 address could be meant
        ("::g", "IPv6"),
        ("[::1", r"\[IPv6\]"),
        ("[::1]9000", r"\[IPv6\]"),
        ("[127.0.0.1]:9000", "IPv6"),
        ("[::1]:x", "not a number"),
        ("300.1.1.1:9000", "IPv4"),
        ("1.2.3:9000", "IPv4"),
        ("bad_host:9000", "host name"),
        ("-bad:9000", "host name"),
        ("a..b:9000", "host name"),
        ("a" * 64 + ".com", "host name"),
        ("a" * 300, "characters"),
        ("h" * 254, "more than 253"),
    ],
)
def test_rejected_destinations_name_the_option(text: str, why: str) -> None:
    with pytest.raises(DestinationError, match=why) as e:
        parse_host_port(text, 1234, "--livelink")
    assert str(e.value).startswith("--livelink ")


def test_a_long_destination_is_cut_in_the_message() -> None:
    with pytest.raises(DestinationError) as e:
        parse_host_port("x" * 300, 1234, "--vmc")
    assert len(str(e.value)) < 200


def test_a_refused_datagram_is_not_counted_as_sent(caplog: pytest.LogCaptureFixture) -> None:
    """Broadcast without SO_BROADCAST: the kernel refuses the datagram (EACCES)."""
    t = UdpTarget("255.255.255.255", 9, "Test")
    try:
        assert t.send(b"x") is False and t.send(b"y") is False
        assert (t.sent, t.errors) == (0, 2) and t.last_error and "ermission" in t.last_error
        assert sum("sending to 255.255.255.255:9 failed" in r.message for r in caplog.records) == 1
    finally:
        t.close()
    with pytest.raises(DestinationError, match="closed"):
        t.send(b"z")


def test_a_datagram_reaches_a_local_ipv6_receiver() -> None:
    if not socket.has_ipv6:
        pytest.skip("no IPv6 on this machine")
    try:
        rx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        rx.bind(("::1", 0))
    except OSError as e:
        pytest.skip(f"cannot bind ::1 ({e})")
    rx.settimeout(5)
    host, port = parse_host_port(f"[::1]:{rx.getsockname()[1]}", 1, "--livelink")
    t = UdpTarget(host, port, "Test")
    try:
        assert t.label == f"[::1]:{port}"
        assert t.send(b"hello") and t.sent == 1
        assert rx.recv(64) == b"hello"
    finally:
        t.close()
        rx.close()


def test_an_unresolvable_host_is_a_destination_error() -> None:
    with pytest.raises(DestinationError, match="cannot resolve"):
        UdpTarget("no-such-host.invalid", 9, "Test")


def test_the_socket_takes_datagrams_only_from_its_receiver() -> None:
    """Bound to loopback for a local receiver, not every interface; no receiver is no error."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there now: each datagram draws a "port unreachable"
    t = UdpTarget("127.0.0.1", port, "Test")
    try:
        assert all(t.send(b"x") for _ in range(4)) and (t.sent, t.errors) == (4, 0)
        assert t._sock is not None and t._sock.getsockname()[0] == "127.0.0.1"
        assert t._sock.getpeername() == ("127.0.0.1", port)
    finally:
        t.close()
