#!/usr/bin/env python3
"""Where a rig's two-axis flow comes from, and how good each source is, by direction of motion.

Usage: oblique.py DIR [YAWS]   (needs numpy)

DIR holds one rig run replayed offline (a rig scenario, e.g. `circle`, at the mounts YAWS,
default 0,90):

    totflow-hil sim --scenario circle --mount-yaw 0,90 --out DIR/r0.csv --out DIR/r1.csv \
        --truth DIR/truth.csv --truth-columns
    totflow --source replay:DIR/r0.csv --source replay:DIR/r1.csv --mount-yaw 0,90 --speed max \
        --out file:DIR/out.bin --measurements DIR/meas.csv --slow DIR/slow.csv --fused DIR/fused.csv

It prints, over the samples where the true |flow| ≥ 25 °/s (the two-axis issue's scope):
1. the rig's output as `check` scores it (valid share, per-axis median |error| in % of |flow|,
   median direction error), then the same per band of the motion's angle to the nearest
   retina's rows;
2. every time-of-travel measurement against the law `|F|²/(u·F)` (`hex-lms.md`), per band of
   the angle between the motion and the measuring retina's rows: the median ratio and the share
   within 30 % of the law, and how many measurements each band gives; then retina 0's fused
   estimate (the `--fused` file's `of_dps`) against the law, per band;
3. the slow method's estimates (measured ones) against the true flow at the moment they
   describe: the best 2×2 linear map of the truth onto the retina's (vx, vy) (its gain along and
   across the rows), and the error left after it, RMS per component, raw and averaged over
   0.2, 0.5 and 1 s (what averaging could still remove).
Frames: a retina at yaw ψ reads OF = u·F along u = (sin ψ, −cos ψ) of the body flow F
(`flow_rate_x/y`, `two-axis.md`).
"""
import csv
import math
import sys

import numpy as np


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def column(rs, key):
    return np.array([float(r[key] or 0.0) for r in rs])


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    d = sys.argv[1]
    yaws = [float(y) for y in (sys.argv[2] if len(sys.argv) > 2 else "0,90").split(",")]
    axes = [np.array([math.sin(math.radians(y)), -math.cos(math.radians(y))]) for y in yaws]

    truth = rows(f"{d}/truth.csv")
    t = column(truth, "t_s")
    tx = np.degrees(column(truth, "flow_rate_x"))
    ty = np.degrees(column(truth, "flow_rate_y"))

    def flow_at(ts):
        return np.stack([np.interp(ts, t, tx), np.interp(ts, t, ty)], 1)

    def off_rows(f, u):
        """Angle (°, 0–90) between the motion f and the rows' direction u."""
        m = np.hypot(f[:, 0], f[:, 1])
        return np.degrees(np.arccos(np.clip(np.abs(f @ u) / np.maximum(m, 1e-9), 0.0, 1.0)))

    bands = [(0, 10), (10, 20), (20, 30), (30, 45), (45, 90)]

    # 1. The rig's output.
    fused = {}
    for r in rows(f"{d}/fused.csv"):
        fused[r["t_s"]] = r  # one row per output tick: retina 0's fused estimate and the rig's flow
    fr = [fused[k] for k in sorted(fused, key=float)]
    ts = column(fr, "t_s")
    out = np.degrees(np.stack([column(fr, "flow_rate_x"), column(fr, "flow_rate_y")], 1))
    q = column(fr, "flow_quality")
    f = flow_at(ts)
    mag = np.hypot(f[:, 0], f[:, 1])
    moving = mag >= 25.0
    valid = moving & (q > 0)
    err = np.abs(out - f) / np.maximum(mag, 1e-9)[:, None]
    dang = np.degrees(
        np.abs(np.angle(np.exp(1j * (np.arctan2(out[:, 1], out[:, 0]) - np.arctan2(f[:, 1], f[:, 0])))))
    )
    near = np.min(np.stack([off_rows(f, u) for u in axes], 1), 1)
    print(f"1. rig output ({len(ts)} ticks, {moving.sum()} with |flow| >= 25 deg/s)")
    print(
        f"   valid {100 * valid.sum() / max(moving.sum(), 1):.1f} %, per-axis median |error| "
        f"{100 * np.median(err[valid, 0]):.1f} / {100 * np.median(err[valid, 1]):.1f} % of |flow|, "
        f"direction {np.median(dang[valid]):.1f} deg"
    )
    for lo, hi in bands:
        k = valid & (near >= lo) & (near < hi)
        if k.sum() < 5:
            continue
        print(
            f"   motion {lo:2d}-{hi:2d} deg off the nearest rows: n {k.sum():5d}  "
            f"x {100 * np.median(err[k, 0]):5.1f} %  y {100 * np.median(err[k, 1]):5.1f} %  "
            f"direction {np.median(dang[k]):5.1f} deg"
        )

    # 2. Time-of-travel measurements against the law.
    meas = rows(f"{d}/meas.csv")
    ret = column(meas, "retina").astype(int)
    td = column(meas, "described_s")
    of = column(meas, "of_dps")
    print("2. time-of-travel measurements against |F|^2/(u.F) (|F| >= 25 deg/s)")
    for i, u in enumerate(axes):
        k = ret == i
        fm = flow_at(td[k])
        mm = np.hypot(fm[:, 0], fm[:, 1])
        proj = fm @ u
        law = mm**2 / np.where(np.abs(proj) < 1e-6, 1e-6, proj)
        ratio = of[k] / law
        ang = off_rows(fm, u)
        for lo, hi in bands:
            s = (mm >= 25.0) & (ang >= lo) & (ang < hi)
            if s.sum() < 10:
                continue
            print(
                f"   retina {i} (yaw {yaws[i]:g}), motion {lo:2d}-{hi:2d} deg off its rows: "
                f"{s.sum():6d} measurements, ratio median {np.median(ratio[s]):5.2f}, "
                f"within 30 % {100 * np.mean(np.abs(ratio[s] - 1) < 0.3):5.1f} %"
            )

    # 2b. Retina 0's fused estimate (the `--fused` file's of_dps) against the law.
    of0 = column(fr, "of_dps")
    ok0 = np.array([r["valid"] == "1" for r in fr])
    proj0 = f @ axes[0]
    law0 = mag**2 / np.where(np.abs(proj0) < 1e-6, 1e-6, proj0)
    ang0 = off_rows(f, axes[0])
    for lo, hi in bands:
        s = moving & ok0 & (ang0 >= lo) & (ang0 < hi)
        if s.sum() < 10:
            continue
        print(
            f"   retina 0's fused estimate, motion {lo:2d}-{hi:2d} deg off its rows: n {s.sum():5d}, "
            f"median |ratio - 1| {100 * np.median(np.abs(of0[s] / law0[s] - 1)):5.1f} %"
        )

    # 3. The slow method.
    slow = [r for r in rows(f"{d}/slow.csv") if r["measured"] == "1"]
    print("3. slow method (measured estimates, |F| 25-50 deg/s at the time they describe)")
    for i, u in enumerate(axes):
        rs = [r for r in slow if int(r["retina"]) == i]
        if len(rs) < 20:
            continue
        tsl = column(rs, "described_s")
        v = np.stack([column(rs, "vx_dps"), column(rs, "vy_dps")], 1)
        fs = flow_at(tsl)
        ms = np.hypot(fs[:, 0], fs[:, 1])
        s = (ms >= 25.0) & (ms < 50.0)
        if s.sum() < 20:
            continue
        # The truth in the retina's frame: along its rows (u) and across them (u⊥).
        perp = np.array([-u[1], u[0]])  # u⊥ = (cos ψ, sin ψ)
        fr_ = np.stack([fs @ u, fs @ perp], 1)
        a = np.linalg.lstsq(fr_[s], v[s], rcond=None)[0]
        res = v - fr_ @ a
        line = [f"   retina {i}: n {s.sum()}, gain along {a[0, 0]:.2f} across {a[1, 1]:.2f} (cross terms "
                f"{a[1, 0]:+.2f} {a[0, 1]:+.2f}); error after it, RMS per component:"]
        for w_s in (0.0, 0.2, 0.5, 1.0):
            w = max(1, int(round(w_s / 0.02)))
            k = np.ones(w) / w
            r2 = np.stack([np.convolve(res[:, 0], k, "same"), np.convolve(res[:, 1], k, "same")], 1)
            line.append(f"{'raw' if w == 1 else f'{w_s:g} s'} {math.sqrt(np.mean(r2[s] ** 2)):.1f}")
        print(" ".join(line[:1]) + " " + ", ".join(line[1:]) + " deg/s")


if __name__ == "__main__":
    main()
