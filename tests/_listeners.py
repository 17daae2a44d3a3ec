"""Which sockets a process tree can be reached on: read from /proc (Linux), no dependencies.

``listeners(pid)`` lists, for ``pid`` and its descendants, every TCP socket in LISTEN state
and every UDP socket that is bound and not connected (it takes datagrams from anyone), with
its local address. ``watch(cmd)`` runs a command and samples them until it exits.
"""

from __future__ import annotations

import ipaddress
import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

_TCP_LISTEN = "0A"
_UDP_UNCONNECTED = "07"


@dataclass(frozen=True)
class Listener:
    proto: str  # tcp, tcp6, udp, udp6
    address: str
    port: int
    pid: int
    cmdline: str

    @property
    def loopback(self) -> bool:
        ip = ipaddress.ip_address(self.address)
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        return ip.is_loopback

    def __str__(self) -> str:
        return f"{self.proto} {self.address}:{self.port} (pid {self.pid}: {self.cmdline[:120]})"


def _hex_address(text: str) -> tuple[str, int]:
    # /proc/net/tcp: "0100007F:1F90" -- the address in host byte order, 32-bit words (IPv6: four)
    addr, port = text.split(":")
    raw = bytes.fromhex(addr)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(words)), int(port, 16)


def _table(name: str) -> dict[int, tuple[str, int, str, bool]]:
    """inode -> (address, port, state, connected) of /proc/net/<name>."""
    out = {}
    try:
        lines = Path("/proc/net", name).read_text().splitlines()[1:]
    except OSError:
        return out
    for line in lines:
        f = line.split()
        (a, p), (_, rport) = _hex_address(f[1]), _hex_address(f[2])
        out[int(f[9])] = (a, p, f[3], rport != 0)
    return out


def descendants(pid: int) -> list[int]:
    """pid and every process below it (from /proc/*/stat parent ids)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rpartition(")")[2].split()[1])
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return inodes
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def listeners(pid: int) -> set[Listener]:
    """The listening TCP and unconnected bound UDP sockets of pid's process tree."""
    tables = {name: _table(name) for name in ("tcp", "tcp6", "udp", "udp6")}
    found = set()
    for p in descendants(pid):
        inodes = _socket_inodes(p)
        if not inodes:
            continue
        try:
            cmd = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            cmd = "?"
        for name, table in tables.items():
            for inode in inodes & table.keys():
                addr, port, state, connected = table[inode]
                tcp_listen = name.startswith("tcp") and state == _TCP_LISTEN
                udp_open = name.startswith("udp") and state == _UDP_UNCONNECTED and not connected
                if tcp_listen or udp_open:
                    found.add(Listener(name, addr, port, p, cmd.strip()))
    return found


@dataclass
class Watched:
    returncode: int
    stdout: str
    stderr: str
    seen: set[Listener]
    samples: int

    @property
    def exposed(self) -> list[Listener]:
        return sorted((s for s in self.seen if not s.loopback), key=str)


def watch(cmd: list[str], env: dict[str, str] | None = None, timeout: float = 120.0,
          every: float = 0.02, cwd: str | None = None) -> Watched:  # fmt: skip
    """Run cmd, sampling its process tree's listeners every ``every`` s until it exits."""
    import tempfile

    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, cwd=cwd)
        seen: set[Listener] = set()
        samples = 0
        deadline = time.monotonic() + timeout
        try:
            while proc.poll() is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{cmd} did not finish within {timeout} s")
                seen |= listeners(proc.pid)
                samples += 1
                time.sleep(every)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        out.seek(0)
        err.seek(0)
        return Watched(proc.returncode, out.read().decode(errors="replace"),
                       err.read().decode(errors="replace"), seen, samples)  # fmt: skip
