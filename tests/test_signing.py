"""MAVLink 2 signing end to end: key files, the sim with a key against forged packets, the app's link with a key,
provisioning a vehicle, the refusal to fly unsigned against a vehicle that signs, and a signed `offboard fly`
whose run folder never holds the key. Real processes and UDP sockets on 127.0.0.1, ephemeral ports."""

from __future__ import annotations

import asyncio
import os
import re
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sim_harness import HOST, REPO, Client, SimProcess, udp_socket

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink

from offboard.analysis.recorded_config import parse_assignment
from offboard.analysis.replay import replay
from offboard.app.link import MavLink, sender
from offboard.app.settings import LinkSettings
from offboard.app.signing import provision, vehicle_signs
from offboard.cli.fly import free_udp_port, launch_simulator, stop_simulator
from offboard.core.keys import SIGNING_EPOCH_UNIX_S, is_signed_packet, setup_signing, write_key
from offboard.records.reader import load_run
from offboard.records.tlog import read_tlog_file
from sim_bridge.mavlink_sim import _EventMessage

ARM, TAKEOFF, FORCE = 400, 22, 21196
NAN = float("nan")


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


def _cli(*args: str, timeout: float = 60.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env or _env())


def _sign(client: Client, key: bytes, link_id: int) -> None:
    setup_signing(client.mav.signing, key, link_id, time.time())


def _result(c: Client, command: int, *params: float) -> int:
    """The result of the sim's COMMAND_ACK to ``command`` (an ACK must come)."""
    ack = c.command(command, *params)
    assert ack is not None, f"no COMMAND_ACK to {command}"
    return int(ack.result)


def _refused(stderr: str, link: str) -> dict[str, int]:
    """The sim's exit line, one link's counters: ``api: bad_sign=2 unsigned=3`` -> {...}."""
    m = re.search(rf"{link}: ([^;]*)", stderr.splitlines()[-1])
    assert m is not None, stderr
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", m.group(1))}


# -- key files ------------------------------------------------------------------------------------------------


def test_keygen_writes_32_random_bytes_mode_0600_and_refuses_to_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "vehicle.key"
    res = _cli("keygen", str(path))
    assert res.returncode == 0, res.stderr
    key = path.read_bytes()
    assert len(key) == 32 and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert key.hex() not in res.stdout + res.stderr and repr(key)[2:-1] not in res.stdout + res.stderr
    again = _cli("keygen", str(path))
    assert again.returncode == 2 and again.stderr.strip().count("\n") == 0 and "exists" in again.stderr
    assert path.read_bytes() == key
    path.chmod(0o644)
    forced = _cli("keygen", str(path), "--force")
    assert forced.returncode == 0, forced.stderr
    assert path.read_bytes() != key and stat.S_IMODE(path.stat().st_mode) == 0o600


def _bad_key(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / "bad.key"
    if kind == "short":
        path.write_bytes(os.urandom(31))
    elif kind == "long":
        path.write_bytes(os.urandom(33))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "open":
        path.write_bytes(os.urandom(32))
        path.chmod(0o644)
        return path
    elif kind == "directory":
        path.mkdir()
        return path
    elif kind == "missing":
        return path
    path.chmod(0o600)
    return path


BAD = {"short": "31 bytes", "long": "more than 32 bytes", "empty": "0 bytes", "open": "mode 0644",
       "directory": "not a regular file", "missing": "cannot read"}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_a_bad_key_file_is_one_clear_line_rc_2_for_the_sim_and_the_app(tmp_path: Path, kind: str) -> None:
    path = _bad_key(tmp_path, kind)
    runs = [
        subprocess.run([sys.executable, "-m", "sim_bridge", "--key", str(path), "--camera", "off",
                        "--ports", "api=0,api_local=0,gcs=0,gcs_local=0,truth=0,camera=0"],
                       capture_output=True, text=True, timeout=60, cwd=REPO, env=_env()),
        _cli("run", "--connect", f"udpin:{HOST}:{free_udp_port()}", "--camera", "sim:1", "--key", str(path),
             "--out", str(tmp_path / "runs")),
    ]
    for res in runs:
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip().count("\n") == 0 and "Traceback" not in res.stderr, res.stderr
        assert str(path) in res.stderr and BAD[kind] in res.stderr, res.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


# -- the sim with a key -----------------------------------------------------------------------------------------


def test_a_keyed_sim_refuses_and_counts_every_forged_packet_even_a_forced_disarm_in_the_air(tmp_path: Path) -> None:
    key = os.urandom(32)
    path = tmp_path / "vehicle.key"
    write_key(path, key)
    sim = SimProcess("--speed", "4", "--key", str(path))
    sim.start()
    try:
        c = sim.api
        assert c.remote is not None
        _sign(c, key, 3)
        hb = c.recv("HEARTBEAT", 5.0)  # (the client checks the sim's signatures with the key)
        assert hb is not None and hb.get_signed()
        assert _result(c, ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert _result(c, TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN) == mavlink.MAV_RESULT_ACCEPTED
        state = c.recv("EXTENDED_SYS_STATE", 20.0, cond=lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR)
        assert state is not None and state.get_signed()
        accepted = c.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        signed_request = accepted.pack(c.mav)  # a signed packet the sim accepts once ...
        c.sock.sendto(signed_request, c.remote)
        assert c.recv("COMMAND_ACK", 5.0, cond=lambda m: m.command == mavlink.MAV_CMD_REQUEST_MESSAGE) is not None

        forger = Client(udp_socket(), c.remote, sysid=66, compid=190)  # another process, another system
        disarm = forger.mav.command_long_encode(1, 1, ARM, 0, 0, FORCE, 0, 0, 0, 0, 0)
        unsigned = [disarm.pack(forger.mav) for _ in range(3)]
        setpoint = forger.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0)
        unsigned.append(setpoint.pack(forger.mav))
        unsigned.append(forger.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(forger.mav))  # accepted unsigned, moves nothing
        setup_signing(forger.mav.signing, os.urandom(32), 9, time.time())  # a random key
        random_key = [disarm.pack(forger.mav) for _ in range(2)]
        setup_signing(forger.mav.signing, key, 7, time.time() - 600)  # the right key, ten minutes ago: old
        old = [disarm.pack(forger.mav)]
        replayed = [signed_request, signed_request]  # ... and never again
        poser = Client(udp_socket(), c.remote)  # the client's own stream (link id 3, 255/190), a day ahead
        setup_signing(poser.mav.signing, os.urandom(32), 3, time.time() + 86400)
        poisoned = [disarm.pack(poser.mav)]
        poser.sock.close()
        for data in unsigned + random_key + old + replayed + poisoned:
            forger.sock.sendto(data, c.remote)
        # nothing of it acted: armed, in the air, no ACK anywhere, the forger hears nothing; the counters reported
        after = c.drain(3.0)
        heartbeats = [m for m in after if m.get_type() == "HEARTBEAT"]
        assert heartbeats and all(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in heartbeats)
        landed = [m.landed_state for m in after if m.get_type() == "EXTENDED_SYS_STATE"]
        assert landed and set(landed) == {mavlink.MAV_LANDED_STATE_IN_AIR}
        assert not [m for m in after if m.get_type() == "COMMAND_ACK"]
        forger.sock.setblocking(False)
        with pytest.raises(BlockingIOError):
            forger.sock.recvfrom(65535)
        told = {m.name: m.value for m in after if m.get_type() == "NAMED_VALUE_INT"}
        assert told.get("unsigned") == 4 and told.get("bad_sign") == 6, told
        forger.sock.close()
        # the forged packet on the client's stream did not push its replay window: its next command is obeyed
        assert _result(c, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == mavlink.MAV_RESULT_ACCEPTED
    finally:
        sim.stop()
    assert sim.proc is not None and sim.proc.stderr is not None
    err = sim.proc.stderr.read()
    assert _refused(err, "api") == {"bad_sign": 6, "unsigned": 4}, err


def test_provisioning_a_vehicle_then_the_unsigned_probe_sees_it_sign(tmp_path: Path) -> None:
    port = free_udp_port()
    cmd = [sys.executable, "-m", "sim_bridge", "--camera", "off",
           "--ports", f"api={port},api_local=0,gcs=0,gcs_local=0,truth=0,camera=0"]  # fmt: skip
    proc, info = launch_simulator(cmd, subprocess.PIPE, 30.0, cwd=REPO)
    try:
        assert info.get("ready")
        settings = LinkSettings(connect=f"udpin:{HOST}:{port}")
        assert asyncio.run(vehicle_signs(settings, 5.0)) is False
        key = os.urandom(32)
        assert asyncio.run(provision(settings, key, 5.0)) is None
        assert asyncio.run(vehicle_signs(settings, 5.0)) is True
        assert asyncio.run(provision(settings, os.urandom(32), 3.0)) is not None  # another key: refused now
    finally:
        stop_simulator(proc, wait=5.0)


def test_offboard_run_refuses_to_fly_unsigned_against_a_vehicle_that_signs(tmp_path: Path) -> None:
    path = tmp_path / "vehicle.key"
    write_key(path)
    port = free_udp_port()
    cmd = [sys.executable, "-m", "sim_bridge", "--camera", "off", "--key", str(path),
           "--ports", f"api={port},api_local=0,gcs=0,gcs_local=0,truth=0,camera=0"]  # fmt: skip
    proc, info = launch_simulator(cmd, subprocess.PIPE, 30.0, cwd=REPO)
    try:
        assert info.get("ready")
        res = _cli("run", "--connect", f"udpin:{HOST}:{port}", "--camera", "sim:1", "--out", str(tmp_path / "runs"))
    finally:
        stop_simulator(proc, wait=5.0)
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.strip().count("\n") == 0
    assert "signs its packets" in res.stderr and "--allow-unsigned" in res.stderr
    assert not (tmp_path / "runs").exists()


def test_offboard_run_with_a_key_refuses_a_vehicle_that_does_not_sign(tmp_path: Path) -> None:
    path = tmp_path / "vehicle.key"
    write_key(path)
    port = free_udp_port()
    cmd = [sys.executable, "-m", "sim_bridge", "--camera", "off",
           "--ports", f"api={port},api_local=0,gcs=0,gcs_local=0,truth=0,camera=0"]  # fmt: skip
    proc, info = launch_simulator(cmd, subprocess.PIPE, 30.0, cwd=REPO)
    try:
        assert info.get("ready")
        res = _cli("run", "--connect", f"udpin:{HOST}:{port}", "--camera", "sim:1", "--key", str(path),
                   "--out", str(tmp_path / "runs"))
    finally:
        stop_simulator(proc, wait=5.0)
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.strip().count("\n") == 0 and "does not sign" in res.stderr and "--setup-signing" in res.stderr
    assert not (tmp_path / "runs").exists()


# -- the app's link with a key ----------------------------------------------------------------------------------


def test_the_app_link_with_a_key_hands_on_only_packets_signed_with_it_and_counts_the_rest() -> None:
    key = os.urandom(32)

    async def main() -> MavLink:
        link = MavLink(f"udpin:{HOST}:0", heartbeat_hz=0)
        link.sign_with(key)
        seen: list[str] = []
        link.add_listener(lambda m: seen.append(m.get_type()))
        await link.open()
        addr = link.local_address
        assert addr is not None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        hb = vehicle.heartbeat_encode(2, 12, 0, 0, 4)
        sock.sendto(hb.pack(vehicle), addr)  # unsigned
        setup_signing(vehicle.signing, os.urandom(32), 0, time.time())
        sock.sendto(hb.pack(vehicle), addr)  # a random key
        setup_signing(vehicle.signing, key, 0, time.time())
        good = hb.pack(vehicle)
        sock.sendto(good, addr)
        sock.sendto(good, addr)  # replayed
        setup_signing(vehicle.signing, os.urandom(32), 0, time.time() + 86400)  # the vehicle's stream, a day ahead
        sock.sendto(hb.pack(vehicle), addr)
        setup_signing(vehicle.signing, key, 0, time.time())
        sock.sendto(hb.pack(vehicle), addr)  # still accepted: the forgery did not move the replay window
        event = _EventMessage(bytes(range(1, 20)))  # an id pymavlink does not know: it checks no signature of it
        sock.sendto(event.pack(vehicle), addr)
        setup_signing(vehicle.signing, os.urandom(32), 0, time.time())
        sock.sendto(event.pack(vehicle), addr)
        vehicle.signing.secret_key, vehicle.signing.sign_outgoing = None, False
        sock.sendto(event.pack(vehicle), addr)
        await asyncio.sleep(0.3)
        sock.close()
        await link.close()
        assert seen == ["HEARTBEAT", "HEARTBEAT", "UNKNOWN_410"]
        return link

    link = asyncio.run(main())
    assert link.stats.dropped == {"unsigned": 2, "bad_sign": 4}
    assert link.stats.by_type == {"HEARTBEAT": 2, "UNKNOWN_410": 1} and link.stats.signed_rx == 3


# -- a signed flight ----------------------------------------------------------------------------------------------


def test_a_signed_offboard_fly_completes_and_its_key_is_nowhere_in_the_run_folder(tmp_path: Path) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, "-m", "offboard.cli", "fly", "--duration", "2", "--api-port", "0",
                             "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env={**_env(), "TMPDIR": str(tmp)})  # fmt: skip
    key, mode = None, None
    deadline = time.monotonic() + 120
    while key is None and proc.poll() is None and time.monotonic() < deadline:
        for p in tmp.glob("offboard-*.key"):  # the run's key, for the sim, while it flies
            with open(p, "rb") as fh:
                data = fh.read()
            if len(data) == 32:
                key, mode = data, stat.S_IMODE(os.stat(p).st_mode)
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stdout + stderr
    assert "outcome: completed" in stdout and ", signed" in stdout
    assert key is not None and mode == 0o600
    assert list(tmp.glob("offboard-*.key")) == []  # removed at the end
    files = [p for p in out.rglob("*") if p.is_file()]
    assert any(p.name == "flight.tlog" for p in files) and any(p.name == "config.json" for p in files)
    for p in files:
        data = p.read_bytes()
        for form in (key, key.hex().encode(), key.hex().upper().encode(), repr(key).encode(), repr(list(key)).encode()):
            assert form not in data, p
    # every packet of the tlog, in and out, is signed, and verifies with the run's key
    (tlog,) = [p for p in files if p.name == "flight.tlog"]
    records, stats = read_tlog_file(tlog)
    assert len(records) > 1000 and not stats.bad_spans
    parser = mavlink.MAVLink(None)
    parser.signing.secret_key = key
    parser.signing.timestamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 1e5) - 6_000_000_000  # (window: the run)
    good = []
    for r in records:
        assert is_signed_packet(r.raw), r.type
        if r.type.startswith("UNKNOWN_"):  # pymavlink checks no signature of an id it does not know
            assert parser.check_signature(bytearray(r.raw), *sender(r.msg)), r.type
        else:
            (m,) = parser.parse_buffer(r.raw)
            assert m.get_type() == r.type and m.get_signed(), r.type
            good.append(m)
    assert {m.get_srcComponent() for m in good} == {1, 191}  # the sim's packets and the app's
    # the signed record replays bit for bit but for the signature block (the key is not recorded); a change shows
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    same = replay(load_run(run_dir)).diff_summary()
    assert same["setpoints_recorded"] > 200 and same["identical"] == same["setpoints_recorded"]
    changed = replay(load_run(run_dir), [parse_assignment("rates_gains.k1=0.5")]).diff_summary()["by_phase"]
    assert changed["servo"]["identical"] < 0.05 * changed["servo"]["steps"]
    assert changed["takeoff"]["identical"] == changed["takeoff"]["steps"]
