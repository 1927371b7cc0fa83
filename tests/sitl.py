"""The real SITLs for tests: PX4 SIH and ArduCopter, each in its own network namespace with its clients.

The SITL builds are in ``../shared/sitl`` from the project root (its README.md); :func:`sitl_root` skips the test
with a clear message when they are absent, so the suite still runs on any machine (``OFFBOARD_REQUIRE_SITL=1``,
which ``.ci/run`` sets when the folder is there, turns every such skip into a failure).

A :class:`Namespace` is a holder process made by ``unshare --net --mount``: a private network namespace (its own
loopback, so the SITLs' fixed ports cannot meet another flight's) and a private mount namespace whose ``/tmp`` is
a directory of the scratch directory (which is in /var/tmp, outside the covered /tmp): PX4 keeps its lock and its
client socket in ``/tmp/px4_lock-0`` / ``/tmp/px4-sock-0``, which another flight's PX4 would share otherwise.
Processes are started inside with ``nsenter`` (the SITL with both namespaces, the clients - the app, the pose
camera - with the network only, so their run folders land where the test asked); the test's own pymavlink
connections are opened by a thread that has joined the network namespace (:meth:`Namespace.mavlink`), and a
socket stays in the namespace it was made in. Everything started is stopped, in reverse order, by
:meth:`Namespace.close` (SIGTERM, then SIGKILL), then the holder; the scratch directory is removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TypeVar

import pytest
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
CLONE_NEWNET = 0x40000000
T = TypeVar("T")


def skip(reason: str) -> None:
    """Skip the test; fail it instead when ``OFFBOARD_REQUIRE_SITL=1`` (``.ci/run`` sets it where the SITLs are)."""
    if os.environ.get("OFFBOARD_REQUIRE_SITL") == "1":
        pytest.fail(f"OFFBOARD_REQUIRE_SITL=1 but: {reason}")
    pytest.skip(reason)


def sitl_root() -> Path:
    """``../shared/sitl`` from the project root, or skip the test."""
    root = (ROOT.parent / "shared" / "sitl").resolve()
    if not (root / "px4" / "bin" / "px4").is_file() or not (root / "ardupilot" / "arducopter").is_file():
        skip(f"SITL builds not found at {root} (../shared/sitl from the project root; see its README.md)")
    if shutil.which("unshare") is None or shutil.which("nsenter") is None or shutil.which("ip") is None:
        skip("SITL tests need unshare, nsenter and ip (util-linux, iproute2) for their network namespace")
    return root


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


@dataclass
class Namespace:
    """A private network + mount namespace and the processes started in it (see the module docstring)."""

    scratch: Path
    holder: subprocess.Popen[bytes]
    procs: list[Proc] = field(default_factory=list)

    @classmethod
    def create(cls) -> Namespace:
        # not under /tmp, which the mount namespace covers with scratch/tmp
        scratch = Path(tempfile.mkdtemp(prefix="offboard-sitl-", dir="/var/tmp" if Path("/var/tmp").is_dir() else None))
        (scratch / "tmp").mkdir()
        script = f"mount --bind {scratch / 'tmp'} /tmp && ip link set lo up && echo ready && exec sleep infinity"
        holder = subprocess.Popen(["unshare", "--net", "--mount", "--propagation", "private", "sh", "-c", script],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        assert holder.stdout is not None
        line = holder.stdout.readline()
        if line.strip() != b"ready":
            err = holder.stderr.read().decode(errors="replace") if holder.stderr else ""
            holder.kill()
            holder.wait()
            shutil.rmtree(scratch, ignore_errors=True)
            skip(f"cannot make a network namespace for the SITL (unshare --net --mount, needs root or user "
                 f"namespaces): {err.strip()}")
        return cls(scratch, holder)

    def nsenter(self, mount: bool = False, cwd: Path | None = None) -> list[str]:
        """The nsenter prefix (entering the mount namespace resets the working directory: ``--wd`` sets it)."""
        return (["nsenter", "-t", str(self.holder.pid), "--net"] + (["--mount"] if mount else [])
                + ([f"--wd={cwd}"] if cwd is not None else []))

    def start(self, name: str, cmd: list[str], *, cwd: Path | None = None, env: dict[str, str] | None = None,
              mount: bool = False, stdout: int | IO[bytes] | None = None) -> Proc:
        """Start ``cmd`` in the namespace (with its private /tmp when ``mount``); its output goes to a log file
        in the scratch directory (stdout may be piped instead, for a ready line)."""
        log = self.scratch / f"{name}.log"
        fh = open(log, "wb")  # the child's own copy stays open; ours is closed below
        try:
            popen = subprocess.Popen(self.nsenter(mount, cwd) + cmd, cwd=cwd, env={**os.environ, **(env or {})},
                                     stdout=fh if stdout is None else stdout, stderr=fh, start_new_session=True)
        finally:
            fh.close()
        proc = Proc(name, popen, log)
        self.procs.append(proc)
        return proc

    def run(self, cmd: list[str], *, mount: bool = False, timeout: float = 30.0,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        """Run a short command in the namespace and wait for it."""
        return subprocess.run(self.nsenter(mount) + cmd, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, **(env or {})})

    def inside(self, fn: Callable[[], T]) -> T:
        """``fn()`` called in a thread that has joined the network namespace (sockets it opens stay there)."""
        result: list[T] = []
        error: list[BaseException] = []

        def body() -> None:
            try:
                libc = ctypes.CDLL(None, use_errno=True)
                fd = os.open(f"/proc/{self.holder.pid}/ns/net", os.O_RDONLY)
                try:
                    if libc.setns(fd, CLONE_NEWNET) != 0:
                        raise OSError(ctypes.get_errno(), "setns into the SITL's network namespace failed")
                finally:
                    os.close(fd)
                result.append(fn())
            except BaseException as exc:  # handed to the caller
                error.append(exc)

        thread = threading.Thread(target=body, name="netns")
        thread.start()
        thread.join()
        if error:
            raise error[0]
        return result[0]

    def mavlink(self, url: str, **kwargs: object) -> mavutil.mavfile:
        """A pymavlink connection opened inside the namespace (source system 255 = a GCS unless told)."""
        kwargs.setdefault("source_system", 255)
        kwargs.setdefault("source_component", 190)
        kwargs.setdefault("dialect", "ardupilotmega")
        return self.inside(lambda: mavutil.mavlink_connection(url, **kwargs))

    def stop(self, proc: Proc, timeout: float = 10.0) -> int | None:
        """SIGTERM to the process group, SIGKILL after ``timeout``; its exit code."""
        p = proc.popen
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5.0)
        return p.returncode

    def close(self) -> None:
        for proc in reversed(self.procs):
            self.stop(proc)
        self.procs.clear()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.holder.pid, signal.SIGKILL)
        self.holder.wait(5.0)
        for pipe in (self.holder.stdout, self.holder.stderr):
            if pipe is not None:
                pipe.close()
        shutil.rmtree(self.scratch, ignore_errors=True)


def wait_for_text(proc: Proc, text: str, timeout: float) -> None:
    """Wait until ``text`` shows in the process's log; fail with the log's tail if it exits or time runs out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in proc.text():
            return
        if proc.popen.poll() is not None:
            break
        time.sleep(0.2)
    tail = "\n".join(proc.text().splitlines()[-30:])
    raise AssertionError(f"{proc.name}: no {text!r} within {timeout} s (exit {proc.popen.poll()}); log:\n{tail}")


# -- PX4 SIH --------------------------------------------------------------------------------------------------


PX4_API = "udpin:127.0.0.1:14540"  # the offboard API link (PX4 sends from 14580)
PX4_GCS = "udpin:127.0.0.1:14550"  # the GCS link (from 18570)
PX4_TRUTH = "udpin:127.0.0.1:19410"  # the SIH display link: HIL_STATE_QUATERNION (ground truth), from 19450


class Px4Sih:
    """PX4 SITL with SIH (``PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim px4 -d etc``) in a fresh directory.

    The build's ``bin/px4-*`` client commands are stored as plain files naming ``px4`` (symlinks flattened), so a
    ``bin`` of real symlinks to ``px4`` is made in the scratch directory and put first on PATH (the start-up
    scripts call ``px4-param`` ...)."""

    def __init__(self, ns: Namespace, root: Path, params: dict[str, float] | None = None) -> None:
        self.ns = ns
        px4 = root / "px4"
        bin_dir = ns.scratch / "px4-bin"
        bin_dir.mkdir()
        for entry in (px4 / "bin").iterdir():
            target = entry if entry.name.endswith(".sh") or entry.name == "px4" else px4 / "bin" / "px4"
            (bin_dir / entry.name).symlink_to(target)
        self.bin_dir = bin_dir
        self.workdir = ns.scratch / "px4"
        self.workdir.mkdir()
        self.env = {"PATH": f"{bin_dir}:{os.environ.get('PATH', '')}", "PX4_SIM_MODEL": "sihsim_quadx",
                    "PX4_SIMULATOR": "sihsim"}
        self.env.update({f"PX4_PARAM_{k}": str(v) for k, v in (params or {}).items()})
        self.proc = ns.start("px4", [str(bin_dir / "px4"), "-d", str(px4 / "etc")], cwd=self.workdir,
                             env=self.env, mount=True)

    def wait_ready(self, timeout: float = 60.0) -> None:
        wait_for_text(self.proc, "Ready for takeoff!", timeout)

    def client(self, *args: str, timeout: float = 20.0) -> str:
        """A ``px4-*`` client command against the running instance (``px4-listener vehicle_status`` ...)."""
        cmd = [str(self.bin_dir / f"px4-{args[0]}"), *args[1:]]
        done = self.ns.run(cmd, mount=True, timeout=timeout, env=self.env)
        return done.stdout + done.stderr

    def shutdown(self) -> int | None:
        """``px4-shutdown``, then what :meth:`Namespace.stop` does if it is still running."""
        if self.proc.popen.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.client("shutdown", timeout=10.0)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.popen.wait(10.0)
        return self.ns.stop(self.proc)


# -- ArduCopter ------------------------------------------------------------------------------------------------


AP_SERIAL0 = "tcp:127.0.0.1:5760"
AP_SERIAL1 = "tcp:127.0.0.1:5762"
AP_SERIAL2 = "tcp:127.0.0.1:5763"
AP_HOME = "-35.363261,149.165230,584,353"


class ArduCopter:
    """``arducopter --model quad --defaults copter.parm -I0`` in a fresh directory (MAVLink 2 on TCP 5760,
    5762, 5763).

    SITL waits at boot for a client on SERIAL0 (5760, "Waiting for connection"): :meth:`connect` opens it, as the
    test's own link. ArduPilot sends STATUSTEXT only on channels that have heard from a GCS, so that link sends
    a heartbeat every second while it waits for the EKF."""

    def __init__(self, ns: Namespace, root: Path) -> None:
        self.ns = ns
        ap = root / "ardupilot"
        self.workdir = ns.scratch / "ardupilot"
        self.workdir.mkdir()
        cmd = [str(ap / "arducopter"), "--model", "quad", "--speedup", "1", "--defaults", str(ap / "copter.parm"),
               "-I0", "--home", AP_HOME]
        self.proc = ns.start("arducopter", cmd, cwd=self.workdir, mount=True)

    def connect(self, timeout: float = 30.0) -> mavutil.mavfile:
        """The test's link on SERIAL0, once SITL listens there; it boots on from that connection."""
        wait_for_text(self.proc, "SERIAL0 on TCP port 5760", timeout)
        conn = self.ns.mavlink(AP_SERIAL0)
        if conn.wait_heartbeat(timeout=timeout) is None:
            raise AssertionError(f"ArduCopter: no HEARTBEAT on SERIAL0:\n{self.proc.text()[-2000:]}")
        return conn

    def wait_ekf_gps(self, conn: mavutil.mavfile, timeout: float = 120.0) -> None:
        """Wait for "EKF3 IMU0 is using GPS" (about 40 s after start) on ``conn``."""
        deadline = time.monotonic() + timeout
        seen: list[str] = []
        beat = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= beat:
                conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                beat = time.monotonic() + 1.0
            msg = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.5)
            if msg is not None:
                seen.append(msg.text)
                if "is using GPS" in msg.text:
                    return
            if self.proc.popen.poll() is not None:
                break
        raise AssertionError(f"ArduCopter: no 'is using GPS' within {timeout} s; STATUSTEXT: {seen[-15:]}\n"
                             f"{self.proc.text()[-2000:]}")


@contextlib.contextmanager
def namespace() -> Iterator[Namespace]:
    ns = Namespace.create()
    try:
        yield ns
    finally:
        ns.close()


def offboard_cmd(*args: str) -> list[str]:
    """``python -m offboard.cli ARGS`` of this checkout (run with the worktree first on PYTHONPATH)."""
    return [sys.executable, "-m", "offboard.cli", *args]


def offboard_env() -> dict[str, str]:
    return {"PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}".rstrip(os.pathsep)}
