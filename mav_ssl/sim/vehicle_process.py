"""Start the built-in vehicle simulator as its own process (for ``mav-ssl sitl`` and tests).

::

    with SimProcess(speedup=5, ekf_delay_s=2, truth_file=path) as sim:
        bridge = Bridge(sim.conn)
        ...
        sim.kill()      # SIGKILL, as a crashed autopilot
        sim.start()     # the same command again (same port)

The process is always killed on exit from the ``with`` block (and by :meth:`close`).
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["SimProcess", "free_port"]


def free_port(kind: str = "tcp") -> int:
    """A port the OS says is free now on 127.0.0.1 (small race: bind it soon)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class SimProcess:
    """``python -m mav_ssl.sim.vehicle`` in a subprocess.

    Parameters
    ----------
    transport : "tcp" (the simulator listens; ``conn`` is ``tcp:127.0.0.1:PORT``) or "udp" (the
        simulator sends to ``udpout:``; ``conn`` is the matching ``udpin:127.0.0.1:PORT``).
    port : port to use (default: a free one).
    scenario, speedup, ekf_delay_s, params (dict), truth_file, firmware, seed, reboot_s : the
        simulator's options (see ``python -m mav_ssl.sim.vehicle --help``).
    extra_args : more command-line arguments.
    """

    def __init__(self, *, transport: str = "tcp", port: int | None = None, scenario: str = "none",
                 speedup: float = 1.0, ekf_delay_s: float = 30.0, params: dict | None = None,
                 truth_file: str | os.PathLike | None = None, firmware: str = "copter", seed: int = 0,
                 reboot_s: float = 2.0, extra_args=(), stderr=None):
        if transport not in ("tcp", "udp"):
            raise ValueError(f"transport must be tcp or udp, got {transport!r}")
        self.transport = transport
        self.port = port or free_port(transport)
        self.truth_file = Path(truth_file) if truth_file else None
        listen = f"tcp:127.0.0.1:{self.port}" if transport == "tcp" else f"udpout:127.0.0.1:{self.port}"
        self.conn = f"tcp:127.0.0.1:{self.port}" if transport == "tcp" else f"udpin:127.0.0.1:{self.port}"
        self.args = [sys.executable, "-m", "mav_ssl.sim.vehicle", "--listen", listen, "--scenario", str(scenario),
                     "--speedup", str(speedup), "--ekf-delay-s", str(ekf_delay_s), "--firmware", firmware,
                     "--seed", str(seed), "--reboot-s", str(reboot_s)]
        for k, v in (params or {}).items():
            self.args += ["--param", f"{k}={v}"]
        if self.truth_file:
            self.args += ["--truth-file", str(self.truth_file)]
        self.args += list(extra_args)
        self.stderr = stderr
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 10.0) -> "SimProcess":
        """Start (or restart) the process and wait until it listens (TCP) or runs (UDP)."""
        if self.proc is not None and self.proc.poll() is None:
            raise RuntimeError("simulator already running")
        root = Path(__file__).resolve().parents[2]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(self.args, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self.stderr)
        if self.transport == "tcp":
            self._wait_tcp(timeout_s)
        return self

    def _wait_tcp(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"simulator exited with {self.proc.returncode}: {' '.join(self.args)}")
            # Probe with a bare TCP connect: the simulator takes it as a client that leaves at once.
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError(f"simulator not listening on port {self.port} after {timeout_s} s")

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL (a crash: sockets close, nothing is flushed)."""
        if self.running:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def close(self) -> None:
        """Stop the process: SIGTERM, then SIGKILL if it does not go within 3 s."""
        if self.running:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)

    def truth_events(self) -> list[dict]:
        """The ground-truth events written so far."""
        if not self.truth_file or not self.truth_file.exists():
            return []
        return [json.loads(line) for line in self.truth_file.read_text().splitlines() if line.strip()]

    def __enter__(self):
        if not self.running:
            self.start()
        return self

    def __exit__(self, *exc):
        self.close()
