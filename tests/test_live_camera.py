"""`offboard run --camera URL` end to end: a live network camera on the TIMESYNC vehicle clock.

The built-in sim runs in real time; a relay in this test turns its camera stream into an HTTP MJPEG
stream (``multipart/x-mixed-replace``, what IP cameras serve) on loopback, and `offboard run` flies
from that URL through OpenCV's FFmpeg reader, JPEG artefacts and all. Nothing tells the app the
frames' sim times: it stamps each on arrival with the vehicle clock it measures with TIMESYNC. The
relay keeps the true (sim) time of every frame it served, so the test can check those stamps: each
must fall a few ms (render, JPEG, HTTP, decode) after the true time of a frame that was served.
"""

import asyncio
import bisect
import csv
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np
import pytest

from offboard.cli.fly import HOST, SimulatorProcess, free_udp_port
from offboard.core.scenario import load_scenario
from sim_bridge.camera_stream import read_frame
from sim_bridge.harness.inprocess import run_scenario

SERVO = 12.0


class MjpegRelay:
    """Frames of the sim's camera stream (TCP) re-served as MJPEG over HTTP on 127.0.0.1."""

    def __init__(self, camera_port: int) -> None:
        self.camera_port = camera_port
        self.served_t: list[float] = []  # sim time of every frame encoded, s
        self._jpeg: tuple[int, bytes] | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        relay = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                last = -1
                while not relay._stop.is_set():
                    newest = relay.newer_than(last)
                    if newest is None:
                        continue
                    last, jpg = newest
                    head = b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpg)
                    try:
                        self.wfile.write(head + jpg + b"\r\n")
                        self.wfile.flush()
                    except (BrokenPipeError, ConnectionResetError):
                        return

            def log_message(self, *args: object) -> None:
                pass

        self.http = ThreadingHTTPServer((HOST, 0), Handler)
        self.http.daemon_threads = True
        self.url = f"http://{HOST}:{self.http.server_address[1]}/stream.mjpg"

    def newer_than(self, seq: int) -> tuple[int, bytes] | None:
        """The newest JPEG frame if it is not ``seq``, waiting up to 0.5 s for one."""
        with self._cond:
            self._cond.wait_for(lambda: self._stop.is_set() or (self._jpeg is not None and self._jpeg[0] != seq), 0.5)
            return self._jpeg if self._jpeg is not None and self._jpeg[0] != seq else None

    async def _pump(self) -> None:
        reader, writer = await asyncio.open_connection(HOST, self.camera_port)
        while not self._stop.is_set():  # the sim renders at 30 Hz, so a read never waits long
            try:
                frame = await read_frame(reader, writer)
            except (asyncio.IncompleteReadError, ConnectionError):
                break
            image = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width)
            ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            with self._cond:
                self._jpeg = (frame.seq, jpg.tobytes())
                self.served_t.append(frame.t_us * 1e-6)
                self._cond.notify_all()
        writer.close()

    def __enter__(self) -> "MjpegRelay":
        threading.Thread(target=self.http.serve_forever, daemon=True).start()
        self._pump_thread = threading.Thread(target=lambda: asyncio.run(self._pump()), daemon=True)
        self._pump_thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self.http.shutdown()
        self._pump_thread.join(5)


def test_run_flies_from_a_live_mjpeg_camera_stamped_by_timesync(tmp_path):
    port = free_udp_port()
    sim = SimulatorProcess("paper_ideal_pixels", lockstep=False, speed=1.0, sensors="model", api_port=port,
                           log_path=tmp_path / "sim.log")
    out = tmp_path / "runs"
    with sim, MjpegRelay(sim.info["ports"]["camera"]) as relay:
        res = subprocess.run(
            [sys.executable, "-m", "offboard.cli", "run", "--connect", f"udpin:{HOST}:{port}",
             "--camera", relay.url, "--scenario", "paper_ideal_pixels", "--duration", str(SERVO), "--out", str(out),
             "--mode", "torque"],  # the torque law, as the in-process reference below flies
            capture_output=True, text=True, timeout=240,
        )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "outcome: completed" in res.stdout
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]

    # the same servo time of the in-process closed loop on exact features: real time, JPEG and the EKF
    # cost a few cm (test_fly.py holds the lockstep flights to 2-5 cm)
    with open(run_dir / "control.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["phase"] == "servo"]
    servo_time = float(rows[-1]["t"]) - float(rows[0]["t"])
    assert SERVO - 0.02 <= servo_time < SERVO + 1.0  # real time: the servo rows start a control tick late
    reference = run_scenario(load_scenario("paper_ideal_pixels").with_sensing(features="exact"), duration=servo_time)
    assert float(rows[-1]["y"]) == pytest.approx(reference.column("y")[-1], abs=0.10)
    assert float(rows[-1]["z"]) == pytest.approx(reference.column("z")[-1], abs=0.15)
    assert float(rows[-1]["delta1_norm"]) == pytest.approx(reference.column("delta1_norm")[-1], rel=0.3)

    with open(run_dir / "frames.csv", newline="") as fh:
        stamped = [float(r["t"]) for r in csv.DictReader(fh) if r["status"] == "ok"]
    assert len(stamped) > 20 * SERVO  # ~30 Hz from the camera, through JPEG and FFmpeg
    served = sorted(relay.served_t)
    delays = []
    for t in stamped:
        i = bisect.bisect_right(served, t) - 1
        assert i >= 0, f"frame stamped {t:.4f} s before the first frame served ({served[0]:.4f} s)"
        delays.append(t - served[i])
    delays = np.array(delays)
    # stamp = arrival on the TIMESYNC clock: after the true time, by the render -> JPEG -> HTTP -> decode path
    # (the renderer's one per-pixel ray cast takes 5-7 ms CPU a frame, docs/sim.md, of the 0-30 ms allowed)
    assert np.median(delays) == pytest.approx(0.015, abs=0.015)
    assert np.percentile(delays, 95) < 0.045
