#!/usr/bin/env python3
"""What the slow method reads over the closed-loop ground, motion by motion (stdlib only).

Usage: slow_patch.py [--bin DIR] [--height M] [--speed M_S] [--headings N] [--duration S]
                     [--scenario NAME] [--work DIR]

Flies the two-retina rig (mounts 0,90) over the `hover` scenario's ground (the ground `fly`
renders) through pose files it writes: a still vehicle, then a constant translation at
`--speed` m/s (default 0.2) at `--height` m (default 3) along `--headings` headings (default 8,
from north), then a constant roll and a constant pitch rate giving the same image speed. Each
run is rendered with `totflow-hil sim --poses … --truth-columns` and replayed through `totflow
--speed max --slow` (binaries from `--bin`, default `target/release`). Per run and retina it
prints the true image velocity in the retina frame (°/s, `two-axis.md`), the slow method's mean
reading over the run as a share of it along and across the rows (its gain on that path of the
ground), the error's standard deviation per estimate and per one-second mean (°/s), and the
share of valid estimates (after 3 s).

It separates what limits the hover flow: with the vehicle still the error is the pixels' noise;
moving, it is the motion read through a gradient that 12 pixels 4.3° apart cannot sample (the
texture's detail finer than the lattice): that error grows with the speed and changes with the
path of the ground the retinas cross.
"""
import argparse
import csv
import math
import os
import statistics as st
import subprocess
import sys


def write_poses(path, duration, kind, height, speed, heading_deg=0.0):
    """A pose CSV (`totflow-hil sim --poses`): 50 Hz, constant motion."""
    w = speed / height  # rad/s of image motion for the rotations
    hd = math.radians(heading_deg)
    vn, ve = speed * math.cos(hd), speed * math.sin(hd)
    with open(path, "w") as f:
        f.write("t_s,north_m,east_m,height_m,roll,pitch,yaw,p,q,r,vel_n,vel_e,vel_d\n")
        n = int(duration * 50) + 1
        for i in range(n):
            t = i * 0.02
            # The rotations pass through level at the middle of the run.
            a = w * (t - duration / 2)
            if kind == "still":
                row = (0, 0, height, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            elif kind == "translate":
                row = (vn * t, ve * t, height, 0, 0, 0, 0, 0, 0, vn, ve, 0)
            elif kind == "roll":
                row = (0, 0, height, a, 0, 0, w, 0, 0, 0, 0, 0)
            else:  # pitch
                row = (0, 0, height, 0, a, 0, 0, w, 0, 0, 0, 0)
            f.write(f"{t:.3f}," + ",".join(f"{x:.6f}" for x in row) + "\n")


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def retina_velocity(fx, fy, yaw_deg):
    """Body flow (rad/s) → image velocity in the retina frame (°/s), `two-axis.md`."""
    fwd, rgt = math.degrees(-fy), math.degrees(fx)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return c * fwd + s * rgt, -s * fwd + c * rgt


def run(args, name, kind, heading=0.0):
    d = args.work
    poses = os.path.join(d, f"{name}-poses.csv")
    write_poses(poses, args.duration, kind, args.height, args.speed, heading)
    r = [os.path.join(d, f"{name}-r{i}.csv") for i in (0, 1)]
    truth = os.path.join(d, f"{name}-truth.csv")
    slow = os.path.join(d, f"{name}-slow.csv")
    sim = [os.path.join(args.bin, "totflow-hil"), "sim", "--scenario", args.scenario,
           "--poses", poses, "--out", r[0], "--out", r[1], "--truth", truth, "--truth-columns"]
    tf = [os.path.join(args.bin, "totflow"), "--source", f"replay:{r[0]}", "--source",
          f"replay:{r[1]}", "--mount-yaw", "0,90", "--speed", "max", "--slow", slow]
    for cmd in (sim, tf):
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            sys.exit(f"slow_patch: {' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()[-400:]}")
    tr = rows(truth)
    mid = tr[len(tr) // 2]
    fx, fy = float(mid["flow_rate_x"]), float(mid["flow_rate_y"])
    est = rows(slow)
    out = []
    for ret, yaw in ((0, 0.0), (1, 90.0)):
        vx, vy = retina_velocity(fx, fy, yaw)
        mine = [e for e in est if e["retina"] == str(ret) and float(e["t_s"]) > 3.0]
        if not mine:
            sys.exit(f"slow_patch: {slow} has no estimate of retina {ret} after 3 s")
        ex = [float(e["vx_dps"]) - vx for e in mine]
        ey = [float(e["vy_dps"]) - vy for e in mine]
        per_s = {}
        for e, a, b in zip(mine, ex, ey):
            per_s.setdefault(int(float(e["t_s"])), []).append((a, b))
        sx = [st.mean(a for a, _ in v) for v in per_s.values()]
        sy = [st.mean(b for _, b in v) for v in per_s.values()]
        valid = sum(e["valid"] == "1" for e in mine) / len(mine)

        def gain(err, v):
            return "    -" if abs(v) < 0.5 else f"{(st.mean(err) + v) / v:5.2f}"

        out.append(f"r{ret} v({vx:5.1f},{vy:5.1f}) gain {gain(ex, vx)} {gain(ey, vy)} "
                   f"sd {st.pstdev(ex):4.2f} {st.pstdev(ey):4.2f} "
                   f"1s {st.pstdev(sx):4.2f} {st.pstdev(sy):4.2f} valid {valid:4.2f}")
    print(f"{name:14s} " + " | ".join(out), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", default="target/release")
    ap.add_argument("--height", type=float, default=3.0)
    ap.add_argument("--speed", type=float, default=0.2)
    ap.add_argument("--headings", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--scenario", default="hover")
    ap.add_argument("--work", default=None)
    args = ap.parse_args()
    if not (args.height > 0 and args.speed > 0 and args.headings >= 1 and args.duration >= 5):
        sys.exit("slow_patch: --height and --speed must be > 0, --headings ≥ 1, --duration ≥ 5 s")
    if args.work is None:
        import tempfile
        args.work = tempfile.mkdtemp(prefix="slow_patch-")
    os.makedirs(args.work, exist_ok=True)
    print(f"# {args.scenario} ground, mounts 0,90, {args.height} m, {args.speed} m/s "
          f"({math.degrees(args.speed / args.height):.1f} °/s of image motion), "
          f"{args.duration} s per run; per retina: true image velocity (x along the rows, y "
          f"across), mean reading / truth, error sd per estimate and per 1-s mean (°/s)")
    run(args, "still", "still")
    for k in range(args.headings):
        h = 360.0 * k / args.headings
        run(args, f"heading-{h:03.0f}", "translate", h)
    run(args, "roll", "roll")
    run(args, "pitch", "pitch")


if __name__ == "__main__":
    main()
