"""Byte transports behind a MAVLink connection string: TCP client, UDP in/out, serial.

Why not ``pymavlink.mavutil.mavlink_connection``: its TCP client prints to stdout on EOF (which
would corrupt ``mav-ssl ... --json`` output), blocks in ``time.sleep`` while reconnecting and
swallows socket errors. Here every transport is non-blocking, never prints, reports its state
(``connected``, ``last_error``) and reconnects on its own schedule from :meth:`Transport.maintain`.
The MAVLink codec itself is pymavlink's.

Connection strings (the ones pymavlink accepts for these links):

- ``tcp:HOST:PORT``     connect to a TCP server (ArduPilot SITL listens on ``tcp:127.0.0.1:5760``);
  reconnects after the peer closes (an autopilot reboot drops the TCP link).
- ``udpin:HOST:PORT``   listen on a UDP port, answer whoever sent last (PX4 SITL's onboard link
  ``udpin:0.0.0.0:14540``). ``udp:HOST:PORT`` is the same, as in pymavlink.
- ``udpout:HOST:PORT``  send to a UDP address; replies come back to the same socket.
- ``serial:DEVICE[:BAUD]`` or ``DEVICE[,BAUD]`` (e.g. ``/dev/ttyAMA0,921600``) — needs pyserial.
"""
from __future__ import annotations

import errno
import os
import select
import socket
from dataclasses import dataclass

__all__ = ["Transport", "TcpClient", "UdpIn", "UdpOut", "SerialPort", "open_transport", "parse_connection"]

#: Outgoing bytes kept while a stream socket cannot take them; beyond this the peer is not reading.
_MAX_OUTBOX = 1 << 20


@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed connection string: ``kind`` is tcp, udpin, udpout or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


def _host_port(rest: str, conn: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"connection {conn!r}: expected HOST:PORT after the scheme, got {rest!r}")
    return host or "127.0.0.1", int(port)


def parse_connection(conn: str, baud: int | None = None) -> ConnectionSpec:
    """Parse a pymavlink-style connection string (see the module docstring)."""
    if not isinstance(conn, str) or not conn:
        raise ValueError(f"connection string must be a non-empty str, got {conn!r}")
    scheme, sep, rest = conn.partition(":")
    if sep and scheme in ("tcp", "udpin", "udp", "udpout"):
        host, port = _host_port(rest, conn)
        kind = {"udp": "udpin"}.get(scheme, scheme)
        return ConnectionSpec(kind, host, port)
    if sep and scheme in ("tcpin", "udpbcast", "mcast", "ws", "wss", "wsserver", "uds", "unix"):
        raise ValueError(
            f"connection {conn!r}: scheme {scheme!r} is not supported by firmware_bridge; "
            "use tcp:, udpin:, udpout: or a serial device"
        )
    if scheme == "serial" and sep:
        conn = rest
    device, b = conn, baud
    for delim in (",", ":"):
        head, d, tail = conn.rpartition(delim)
        if d and tail.isdigit() and head:
            device, b = head, int(tail)
            break
    if not device.startswith(("/dev/", "COM", "\\\\.\\")) and not os.path.exists(device):
        raise ValueError(
            f"connection {conn!r} is neither tcp:/udpin:/udpout:HOST:PORT nor a serial device that exists"
        )
    return ConnectionSpec("serial", device=device, baud=int(b or 57600))


class Transport:
    """Non-blocking byte pipe. Subclasses implement the socket work.

    Attributes
    ----------
    description : the connection string it was opened from.
    connected : whether bytes can currently flow.
    last_error : text of the last socket error ("" if none).
    n_connects, n_disconnects : how often the link came up / went down.
    """

    description: str = ""

    def __init__(self):
        self.connected = False
        self.last_error = ""
        self.n_connects = 0
        self.n_disconnects = 0

    def fileno(self) -> int | None:
        """File descriptor to wait on with ``select`` (None while there is none)."""
        return None

    def recv(self) -> bytes:
        """Whatever bytes are waiting (b"" if none). Never blocks."""
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        """Queue/send ``data``; False if the link is down and the bytes were dropped."""
        raise NotImplementedError

    def maintain(self, now_s: float) -> None:
        """Reconnect / flush as needed; called from the link's poll."""

    def close(self) -> None:
        raise NotImplementedError


class TcpClient(Transport):
    """TCP client that reconnects every ``reconnect_interval_s`` after the peer goes away."""

    def __init__(self, host: str, port: int, *, reconnect_interval_s: float = 0.5, description: str = ""):
        super().__init__()
        self.addr = (host, int(port))
        self.reconnect_interval_s = float(reconnect_interval_s)
        self.description = description or f"tcp:{host}:{port}"
        self._sock: socket.socket | None = None
        self._connecting = False
        self._next_attempt_s = -1e300
        self._outbox = bytearray()
        self._closed = False

    def fileno(self):
        return self._sock.fileno() if self._sock is not None else None

    def _start_connect(self, now_s: float) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        err = s.connect_ex(self.addr)
        self._next_attempt_s = now_s + self.reconnect_interval_s
        if err in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
            self._sock, self._connecting = s, True
            self._check_connected()
        else:
            self.last_error = os.strerror(err)
            s.close()

    def _check_connected(self) -> None:
        assert self._sock is not None
        _, w, _ = select.select([], [self._sock], [], 0)
        if not w:
            return
        err = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self.last_error = os.strerror(err)
            self._sock.close()
            self._sock, self._connecting = None, False
            return
        self._connecting = False
        self.connected = True
        self.n_connects += 1
        self._outbox.clear()  # bytes meant for a previous connection are stale

    def _drop(self, why: str) -> None:
        if self._sock is not None:
            self._sock.close()
        was = self.connected
        self._sock, self._connecting, self.connected = None, False, False
        self.last_error = why
        self._outbox.clear()
        if was:
            self.n_disconnects += 1

    def maintain(self, now_s: float) -> None:
        if self._closed:
            return
        if self._sock is None and now_s >= self._next_attempt_s:
            self._start_connect(now_s)
        elif self._connecting:
            self._check_connected()
            if self._connecting and now_s >= self._next_attempt_s + 2.0:
                self._drop("connect timed out")
        if self.connected and self._outbox:
            self._flush()

    def recv(self) -> bytes:
        if not self.connected:
            return b""
        chunks = []
        while True:
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:  # ECONNRESET and friends: the peer is gone
                self._drop(f"recv: {e}")
                break
            if not data:
                self._drop("connection closed by peer")
                break
            chunks.append(data)
            if len(data) < 65536:
                break
        return b"".join(chunks)

    def _flush(self) -> None:
        try:
            n = self._sock.send(self._outbox)
            del self._outbox[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as e:
            self._drop(f"send: {e}")

    def send(self, data: bytes) -> bool:
        if not self.connected:
            return False
        if len(self._outbox) + len(data) > _MAX_OUTBOX:
            self.last_error = "send buffer full (peer not reading)"
            return False
        self._outbox += data
        self._flush()
        return self.connected

    def close(self) -> None:
        self._closed = True
        self._drop("closed")


class _Udp(Transport):
    def __init__(self, description: str):
        super().__init__()
        self.description = description
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._peer: tuple | None = None

    def fileno(self):
        return self._sock.fileno() if self._sock is not None else None

    def recv(self) -> bytes:
        chunks = []
        while self._sock is not None:
            try:
                data, addr = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:  # e.g. ICMP port unreachable reported on the next recv
                self.last_error = f"recv: {e}"
                break
            self._on_datagram(addr)
            chunks.append(data)
        return b"".join(chunks)

    def _on_datagram(self, addr) -> None:
        pass

    def send(self, data: bytes) -> bool:
        if self._peer is None or self._sock is None:
            return False
        try:
            self._sock.sendto(data, self._peer)
            return True
        except OSError as e:
            self.last_error = f"send: {e}"
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self.connected = False


class UdpIn(_Udp):
    """Listens on a UDP port and sends to the address the last datagram came from."""

    def __init__(self, host: str, port: int, description: str = ""):
        super().__init__(description or f"udpin:{host}:{port}")
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, int(port)))

    def _on_datagram(self, addr) -> None:
        if self._peer != addr:
            self._peer = addr
            self.n_connects += 1
        self.connected = True


class UdpOut(_Udp):
    """Sends to a fixed UDP address; the autopilot answers to our ephemeral port."""

    def __init__(self, host: str, port: int, description: str = ""):
        super().__init__(description or f"udpout:{host}:{port}")
        self._peer = (host, int(port))
        self.connected = True
        self.n_connects = 1


class SerialPort(Transport):
    """A UART or USB serial device (needs the ``pyserial`` package)."""

    def __init__(self, device: str, baud: int, description: str = ""):
        super().__init__()
        try:
            import serial  # noqa: PLC0415 - optional dependency, only for serial links
        except ImportError as e:  # pragma: no cover - depends on the installation
            raise ValueError(
                f"serial link {device!r} needs the pyserial package (pip install pyserial)"
            ) from e
        self.description = description or f"{device},{baud}"
        self._port = serial.Serial(device, baudrate=int(baud), timeout=0, write_timeout=0)
        self.connected = True
        self.n_connects = 1

    def fileno(self):
        try:
            return self._port.fileno()
        except Exception:  # pragma: no cover - platform without fds
            return None

    def recv(self) -> bytes:
        try:
            n = self._port.in_waiting
            return self._port.read(n) if n else b""
        except OSError as e:  # pragma: no cover - hardware
            self.last_error = f"recv: {e}"
            self.connected = False
            return b""

    def send(self, data: bytes) -> bool:
        try:
            self._port.write(data)
            return True
        except Exception as e:  # pragma: no cover - hardware (write timeout, unplugged)
            self.last_error = f"send: {e}"
            return False

    def close(self) -> None:
        self._port.close()
        self.connected = False


def open_transport(conn: str, *, baud: int | None = None, reconnect_interval_s: float = 0.5) -> Transport:
    """Open the transport a connection string names (see the module docstring)."""
    spec = parse_connection(conn, baud)
    if spec.kind == "tcp":
        return TcpClient(spec.host, spec.port, reconnect_interval_s=reconnect_interval_s, description=conn)
    if spec.kind == "udpin":
        return UdpIn(spec.host, spec.port, description=conn)
    if spec.kind == "udpout":
        return UdpOut(spec.host, spec.port, description=conn)
    return SerialPort(spec.device, spec.baud, description=conn)
