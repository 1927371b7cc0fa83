"""Test harness: the sim as a separate process on ephemeral loopback ports, and a small MAVLink client.

The client sockets are bound first (port 0), their ports handed to the sim with ``--ports``; the sim
binds its own ports ephemerally too (``api_local=0``...) and reports them on its ready line.
"""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink

from offboard.cli.fly import launch_simulator, stop_simulator

REPO = Path(__file__).resolve().parent.parent
HOST = "127.0.0.1"


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    return s


class Client:
    """A MAVLink 2 endpoint (sysid 255, compid 190 like a GCS) talking to one sim link."""

    def __init__(self, sock: socket.socket, remote: tuple[str, int] | None, sysid: int = 255, compid: int = 190):
        self.sock = sock
        self.remote = remote
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.backlog: list[Any] = []
        self.raw: list[bytes] = []
        self.keep_raw = False

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, msg: Any) -> None:
        assert self.remote is not None
        self.sock.sendto(msg.pack(self.mav), self.remote)

    def _pump(self, timeout: float) -> bool:
        r, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        if not r:
            return False
        data, _ = self.sock.recvfrom(65535)
        if self.keep_raw:
            self.raw.append(data)
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                self.backlog.append(m)
        return True

    def recv(self, types: str | tuple[str, ...] | None = None, timeout: float = 5.0, cond=None) -> Any | None:
        if isinstance(types, str):
            types = (types,)
        deadline = time.monotonic() + timeout
        while True:
            for i, m in enumerate(self.backlog):
                if (types is None or m.get_type() in types) and (cond is None or cond(m)):
                    del self.backlog[: i + 1]
                    return m
            self.backlog.clear()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._pump(left)

    def flush(self) -> None:
        """Discard everything already queued (stale telemetry from before a measurement)."""
        self.backlog.clear()
        while self._pump(0.0):
            pass
        self.backlog.clear()

    def drain(self, duration: float) -> list[Any]:
        """Everything received during ``duration`` wall seconds."""
        out: list[Any] = list(self.backlog)
        self.backlog.clear()
        deadline = time.monotonic() + duration
        while (left := deadline - time.monotonic()) > 0:
            self._pump(left)
            out.extend(self.backlog)
            self.backlog.clear()
        return out

    def command(self, command: int, *params: float, timeout: float = 5.0) -> Any | None:
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        return self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == command)


class SimProcess:
    """``python -m sim_bridge`` on ephemeral ports; always :meth:`stop` it (use as a context manager)."""

    def __init__(self, *args: str, camera: bool = False) -> None:
        self.args = list(args)
        self.camera = camera
        self.proc: subprocess.Popen[str] | None = None
        self.info: dict[str, Any] = {}

    def start(self, timeout: float = 30.0) -> SimProcess:
        self.api = Client(udp_socket(), None)
        self.gcs = Client(udp_socket(), None)
        self.truth = Client(udp_socket(), None)
        ports = f"api={self.api.port},api_local=0,gcs={self.gcs.port},gcs_local=0,truth={self.truth.port},camera=0"
        cmd = [sys.executable, "-m", "sim_bridge", "--ports", ports, *self.args]
        if not self.camera:
            cmd += ["--camera", "off"]
        self.proc, self.info = launch_simulator(cmd, subprocess.PIPE, timeout, cwd=REPO)
        if not self.info.get("ready"):
            self.stop()  # (it has exited, or is stopped now: its stderr is complete)
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise RuntimeError(f"sim did not start: {err}")
        p = self.info["ports"]
        self.api.remote = (HOST, p["api_local"])
        self.gcs.remote = (HOST, p["gcs_local"])
        return self

    def stop(self) -> None:
        stop_simulator(self.proc, wait=5.0)
        for c in ("api", "gcs", "truth"):
            client = getattr(self, c, None)
            if client is not None:
                client.sock.close()

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
