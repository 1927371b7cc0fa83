"""Accuracy and speed of the pixel pipeline (renderer + extractor) against exact geometry.

    python benchmarks/bench_vision.py            # all figures (about a minute)
    python benchmarks/bench_vision.py --poses 200 --quick
    python benchmarks/bench_vision.py --timing-only

Accuracy: random poses with the camera 1-6 m above two stripes 2 m apart (y = -1, +1, along world x),
tilt <= 25 deg, yaw <= 30 deg, kept when both lines are visible over >= 150 px (the extractor cannot
measure what is out of view; the acceptance rate is printed). Errors are the angles between the
extracted and the exact h_i and U (``offboard.core.features.exact_features``), for four cases: noise and
distortion off/on. Timing: frame -> features (``LineExtractor.extract``) on one thread, cold (every
frame detected from scratch) and tracking (a smooth trajectory), at 640x480 and 1280x720; renderer
time per frame. "tracking, render between" extracts each frame right after rendering the next one, as in
the closed loop, where the sim's render and the app's other work run between two extractions: the
extractor then starts with the caches full of other data, and its CPU time per frame is larger than back
to back.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runs without `pip install -e .` too

from offboard.core.camera import CameraConfig
from offboard.core.features import FeaturesLost, WorldLine, exact_features
from offboard.core.geometry import euler_to_rot
from offboard.core.scene import StripeConfig
from offboard.core.vision import ExtractorConfig, LineExtractor
from sim_bridge.renderer import Renderer, parallel_lines

LINES = parallel_lines(2, 2.0)
DISTORTED = CameraConfig(k1=-0.12, k2=0.02, p1=0.0005, p2=-0.0003)
Pose = tuple[np.ndarray, np.ndarray]  # body position (NED) and R (body -> world)


def visible_length_px(cam: CameraConfig, line: WorldLine, position: np.ndarray, rotation: np.ndarray,
                      margin: float = 10.0) -> float:
    """Length in pixels of the part of ``line`` in front of the camera and inside the image."""
    cpos, r_wc = cam.camera_pose(position, rotation)
    s = np.linspace(-60.0, 60.0, 2401)
    pts_w = line.point[None, :] + s[:, None] * line.direction[None, :]
    pc = (pts_w - cpos) @ r_wc  # camera frame
    px, front = cam.project(pc)
    ok = front & (pc[:, 2] > 0.05) & cam.in_image(px, margin)
    seg = np.linalg.norm(np.diff(px, axis=0), axis=1)
    return float(np.sum(seg[ok[1:] & ok[:-1]]))


def sample_poses(cam: CameraConfig, count: int, rng: np.random.Generator, lines: list[WorldLine] = LINES,
                 min_visible_px: float = 150.0) -> tuple[list[Pose], float]:
    """``count`` random visible poses and the acceptance rate of the rejection sampling."""
    out: list[Pose] = []
    tries = 0
    while len(out) < count:
        tries += 1
        pos = np.array([rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), -rng.uniform(1.0, 6.0)])
        while True:
            roll, pitch = rng.uniform(-25.0, 25.0, 2)
            if np.hypot(roll, pitch) <= 25.0:
                break
        yaw = rng.uniform(-30.0, 30.0)
        R = euler_to_rot(*np.radians([roll, pitch, yaw]))
        if all(visible_length_px(cam, ln, pos, R) >= min_visible_px for ln in lines):
            out.append((pos, R))
    return out, count / tries


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), float(a @ b))))


def accuracy(cam: CameraConfig, stripes: StripeConfig, poses: list[Pose], seed: int = 0
             ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Per-pose errors: (h errors (deg, signed match to the exact lines), U errors, lost count)."""
    ren = Renderer(cam, stripes, seed)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=len(LINES), polarity=stripes.polarity, tracking=False))
    h_err: list[float] = []
    u_err: list[float] = []
    lost = wrong_count = 0
    for k, (pos, R) in enumerate(poses):
        frame = ren.render(pos, R, LINES, frame=k)
        f = ex.extract(frame, 0.0)
        truth = exact_features(LINES, pos, R, 0.0)
        if isinstance(f, FeaturesLost):
            lost += 1
            continue
        if f.count != truth.count:
            wrong_count += 1
            continue
        u_err.append(angle_deg(f.U, truth.U))
        for h in f.h:  # match each extracted line to the nearest exact one (the sign must agree)
            h_err.append(min(angle_deg(h, ht) for ht in truth.h))
    return np.array(h_err), np.array(u_err), lost, wrong_count


def timing(cam: CameraConfig, stripes: StripeConfig, poses: list[Pose], tracking: bool, repeats: int = 3
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame times (ms) of ``extract`` - wall clock and this thread's CPU time - and of the renderer.

    The frames are rendered first, then extracted ``repeats`` times in a row (the tracker is reset
    between passes); on a shared machine the thread CPU time is the fairer "one core" figure.
    """
    ren = Renderer(cam, stripes, 0)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=len(LINES), polarity=stripes.polarity, tracking=tracking))
    frames: list[np.ndarray] = []
    r_times: list[float] = []
    r_cpu: list[float] = []
    for k, (pos, R) in enumerate(poses):
        t0, c0 = time.perf_counter(), time.thread_time()
        frames.append(ren.render(pos, R, LINES, frame=k))
        r_cpu.append(time.thread_time() - c0)
        r_times.append(time.perf_counter() - t0)
    wall: list[float] = []
    cpu: list[float] = []
    for _ in range(repeats):
        ex.reset()
        for k, fr in enumerate(frames):
            t0, c0 = time.perf_counter(), time.thread_time()
            ex.extract(fr, k / cam.rate_hz)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - t0)
    return np.array(wall) * 1e3, np.array(cpu) * 1e3, np.array(r_times) * 1e3, np.array(r_cpu) * 1e3


def timing_between_renders(cam: CameraConfig, stripes: StripeConfig, poses: list[Pose]) -> np.ndarray:
    """This thread's CPU time (ms) of ``extract`` per tracked frame when each extraction follows a render."""
    ren = Renderer(cam, stripes, 0)
    ex = LineExtractor(cam, ExtractorConfig(expected_lines=len(LINES), polarity=stripes.polarity))
    frame = ren.render(poses[0][0], poses[0][1], LINES, frame=0)
    cpu: list[float] = []
    for k in range(1, len(poses)):
        nxt = ren.render(poses[k][0], poses[k][1], LINES, frame=k)
        c0 = time.thread_time()
        ex.extract(frame, (k - 1) / cam.rate_hz)
        cpu.append(time.thread_time() - c0)
        frame = nxt
    return np.array(cpu) * 1e3


def trajectory(n: int) -> list[Pose]:
    """A smooth 30 Hz trajectory inside the region (for tracking timings)."""
    t = np.arange(n) / 30.0
    out = []
    for tk in t:
        pos = np.array([0.5 * tk, 0.8 * np.sin(0.4 * tk), -3.0 - 1.5 * np.sin(0.25 * tk)])
        R = euler_to_rot(np.radians(12 * np.sin(0.9 * tk)), np.radians(10 * np.cos(0.7 * tk)),
                         np.radians(20 * np.sin(0.3 * tk)))
        out.append((pos, R))
    return out


def _stats(x: np.ndarray) -> str:
    if x.size == 0:
        return "n=0"
    return f"median {np.median(x):.4f}  p99 {np.percentile(x, 99):.4f}  max {np.max(x):.4f}  (n={x.size})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="skip the 1280x720 timings")
    ap.add_argument("--timing-only", action="store_true", help="skip the accuracy figures")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")

    base = CameraConfig()
    for dist in () if args.timing_only else (False, True):
        cam = DISTORTED if dist else base
        poses, acc = sample_poses(cam, args.poses, np.random.default_rng(args.seed))
        for noise in (0.0, 3.0):
            st = StripeConfig(noise_sigma=noise)
            h, u, lost, wrong = accuracy(cam, st, poses, seed=args.seed)
            print(f"\n640x480 distortion={'on ' if dist else 'off'} noise_sigma={noise:.0f} DN  "
                  f"poses={len(poses)} (acceptance {acc:.0%})  lost={lost}  wrong_count={wrong}")
            print(f"  h_i error deg: {_stats(h)}")
            print(f"  U   error deg: {_stats(u)}")

    print("\nTiming (ms per frame, cv2.setNumThreads(1), distortion on, noise 2 DN)")
    sizes = [(640, 480)] + ([] if args.quick else [(1280, 720)])
    for w, hgt in sizes:
        cam = DISTORTED if w == DISTORTED.width else DISTORTED.scaled(w, hgt)
        st = StripeConfig(noise_sigma=2.0)
        poses, _ = sample_poses(cam, 200, np.random.default_rng(7))
        cold_w, cold_c, rend, rend_c = timing(cam, st, poses, tracking=False)
        track_w, track_c, _, _ = timing(cam, st, trajectory(300), tracking=True)
        track_r = timing_between_renders(cam, st, trajectory(300))
        rows = (
            ("frame->features cold, wall", cold_w),
            ("frame->features cold, cpu", cold_c),
            ("frame->features tracking, wall", track_w),
            ("frame->features tracking, cpu", track_c),
            ("tracking, render between, cpu", track_r),
            ("renderer, wall", rend),
            ("renderer, cpu", rend_c),
        )
        for name, x in rows:
            print(f"  {w}x{hgt} {name:32s} median {np.median(x):6.2f}  p99 {np.percentile(x, 99):6.2f}")
    cam = CameraConfig()  # the flight scenarios' lens (no distortion): renderer only
    poses, _ = sample_poses(cam, 200, np.random.default_rng(7))
    ren = Renderer(cam, StripeConfig(noise_sigma=2.0), 0)
    cpu = []
    for k, (pos, R) in enumerate(poses):
        c0 = time.thread_time()
        ren.render(pos, R, LINES, frame=k)
        cpu.append((time.thread_time() - c0) * 1e3)
    name = "renderer, cpu, no distortion"
    print(f"  640x480 {name:32s} median {np.median(cpu):6.2f}  p99 {np.percentile(cpu, 99):6.2f}")
    try:
        print(f"  load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus (other work inflates wall times)")
    except OSError:
        pass

if __name__ == "__main__":
    main()
