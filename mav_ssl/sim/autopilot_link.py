"""The simulated autopilot's side of the wire: listening sockets and MAVLink channels.

Like ArduPilot SITL, each ``--listen`` address is one channel (a "serial port"): its own MAVLink
sequence numbers and its own message intervals (MAV_CMD_SET_MESSAGE_INTERVAL is per channel).

- ``tcp:HOST:PORT``    listen; one client at a time (SITL's 5760 behaves so); when it goes, the
  next one is accepted. A reboot closes the client and the listener and opens them again.
- ``udpin:HOST:PORT``  listen on a UDP port; send to whoever sent last.
- ``udpout:HOST:PORT`` send to that address (a GCS or module listening with ``udpin:``).
"""
from __future__ import annotations

import errno
import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["ServerEndpoint", "Channel", "parse_listen"]


def parse_listen(spec: str) -> tuple[str, str, int]:
    """("tcp"|"udpin"|"udpout", host, port) from a listen string; ValueError names what it got."""
    scheme, sep, rest = spec.partition(":")
    host, sep2, port = rest.rpartition(":")
    if not sep or not sep2 or scheme not in ("tcp", "udpin", "udpout", "udp") or not port.isdigit():
        raise ValueError(f"--listen {spec!r}: expected tcp:HOST:PORT, udpin:HOST:PORT or udpout:HOST:PORT")
    return ("udpin" if scheme == "udp" else scheme), host or "127.0.0.1", int(port)


class ServerEndpoint:
    """Non-blocking server socket(s) for one listen address."""

    def __init__(self, spec: str):
        self.spec = spec
        self.kind, self.host, self.port = parse_listen(spec)
        self._listener: socket.socket | None = None
        self._sock: socket.socket | None = None
        self._peer = None
        self._outbox = bytearray()
        self.n_clients = 0
        self.n_dropped = 0

    def open(self) -> None:
        if self.kind == "tcp":
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.host, self.port))
            s.listen(1)
            s.setblocking(False)
            self._listener = s
        else:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setblocking(False)
            if self.kind == "udpin":
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((self.host, self.port))
            else:
                self._peer = (self.host, self.port)
            self._sock = s

    def close(self) -> None:
        for s in (self._sock, self._listener):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._sock = self._listener = None
        if self.kind != "udpout":
            self._peer = None

    def fds(self) -> list[int]:
        return [s.fileno() for s in (self._listener, self._sock) if s is not None]

    @property
    def has_peer(self) -> bool:
        if self.kind == "tcp":
            return self._sock is not None
        return self._peer is not None

    def accept(self) -> bool:
        """Accept a waiting TCP client if none is connected; True if a new one came."""
        if self.kind != "tcp" or self._sock is not None or self._listener is None:
            return False
        try:
            c, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return False
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._peer = c, addr
        self._outbox.clear()
        self.n_clients += 1
        return True

    def _drop_client(self) -> None:
        if self.kind == "tcp" and self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = self._peer = None

    def recv(self) -> bytes:
        if self._sock is None:
            return b""
        out = []
        while True:
            try:
                if self.kind == "tcp":
                    data = self._sock.recv(65536)
                    if not data:
                        self._drop_client()
                        break
                else:
                    data, addr = self._sock.recvfrom(65536)
                    if self.kind == "udpin":
                        self._peer = addr
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno in (errno.ECONNREFUSED,):  # udpout peer not listening yet
                    break
                self._drop_client()
                break
            out.append(data)
            if self.kind == "tcp" and len(data) < 65536:
                break
        return b"".join(out)

    def flush(self) -> None:
        if self.kind != "tcp" or self._sock is None or not self._outbox:
            return
        try:
            n = self._sock.send(self._outbox)
            del self._outbox[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._drop_client()

    def send(self, buf: bytes) -> bool:
        if self._sock is None or self._peer is None:
            return False
        if self.kind == "tcp":
            # Whole packets only: a client that does not read loses messages, never half of one
            # (as a full UART buffer would drop them).
            if len(self._outbox) + len(buf) > (1 << 18):
                self.n_dropped += 1
                return False
            self._outbox += buf
            self.flush()
            return self._sock is not None
        try:
            self._sock.sendto(buf, self._peer)
            return True
        except OSError:
            return False


class Channel:
    """One MAVLink channel of the simulated autopilot: endpoint, codec, message intervals."""

    def __init__(self, endpoint: ServerEndpoint, system_id: int, component_id: int):
        self.endpoint = endpoint
        self.mav = mavlink.MAVLink(None, system_id, component_id)
        self.mav.robust_parsing = True
        self.intervals_s: dict[int, float] = {}
        self.next_due_s: dict[int, float] = {}
        self.received: dict[str, int] = {}

    def reset(self) -> None:
        """Forget message intervals (a reboot)."""
        self.intervals_s.clear()
        self.next_due_s.clear()

    def receive(self) -> list:
        data = self.endpoint.recv()
        if not data:
            return []
        msgs = self.mav.parse_buffer(data) or []
        out = []
        for m in msgs:
            name = m.get_type()
            self.received[name] = self.received.get(name, 0) + 1
            if name != "BAD_DATA" and not isinstance(m, mavlink.MAVLink_unknown):
                out.append(m)
        return out

    def send(self, msg) -> bool:
        if not self.endpoint.has_peer:
            return False
        return self.endpoint.send(msg.pack(self.mav))

    def set_interval(self, msg_id: int, interval_s: float | None, t_s: float) -> None:
        if interval_s is None:
            self.intervals_s.pop(msg_id, None)
            self.next_due_s.pop(msg_id, None)
        else:
            self.intervals_s[msg_id] = interval_s
            self.next_due_s[msg_id] = t_s

    def due(self, t_s: float) -> list[int]:
        """Message ids whose interval has come round at sim time ``t_s`` (and schedule the next)."""
        out = []
        for mid, nxt in self.next_due_s.items():
            if t_s + 1e-9 >= nxt:
                out.append(mid)
                iv = self.intervals_s[mid]
                nxt += iv
                self.next_due_s[mid] = nxt if nxt > t_s else t_s + iv
        return out
