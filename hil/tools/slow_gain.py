#!/usr/bin/env python3
"""The slow method's gain per retina axis on a replayed flight, against the truth.

Usage: slow_gain.py SLOW.csv TRUTH.csv [YAWS] [CORNER_HZ]   (needs numpy)

SLOW.csv is `totflow --slow` of a replay, TRUTH.csv the `totflow-hil sim --truth-columns` truth of
the same run (e.g. `sim --scenario hover --poses DIR/…-poses.csv --out r0.csv --out r1.csv
--truth truth.csv --truth-columns`, then `totflow --source replay:r0.csv --source replay:r1.csv
--mount-yaw 0,90 --speed max --slow slow.csv`). YAWS are the mounts (default 0,90): retina
axis vx = u·F, vy = u⊥·F of the body flow F with u = (sin ψ, −cos ψ), u⊥ = (cos ψ, sin ψ)
(`two-axis.md`: yaw-0 retina flow_y = −OF, yaw-90 flow_x = +OF). The truth is seen through the
slow method's 0.15 s exponential window, as the bridge sees the body rates. Prints per axis the
gain (regression through the origin, measured estimates above 1 m), the same in the wobble band
(third-order high-pass at CORNER_HZ, default 0.3 Hz), and the band ratio of the reading to the
rotation alone (what a gyro calibration sees: `RigConfig::use_gyro_gain`), and that ratio with
the tilt's translation modelled (fitted freely, or fixed from the height), and the error left
after the gain (all of it, below CORNER_HZ) against the rotation and translation. Then, from the truth
only, the tilt's translation in that band fitted as c0·ω + c1·∫ω + c2·∫∫ω (−g/h for a pure
tilt) and the band ratio of the total flow to the rotation (1 for an unbiased gyro calibration).
"""
import csv
import math
import sys

import numpy as np

TAU = 0.15


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def filters(corner, dt=0.02):
    a = 2 * math.pi * corner
    k = math.exp(-a * dt)

    def leak(x):
        z, out = 0.0, np.zeros_like(x)
        for i, v in enumerate(x):
            z = k * z + (1 - k) / a * v
            out[i] = z
        return out

    def hp(x):
        return x - a * leak(x - x[0]) - x[0]

    return leak, hp


def main():
    slow, truth = rows(sys.argv[1]), rows(sys.argv[2])
    yaws = [float(y) for y in (sys.argv[3] if len(sys.argv) > 3 else "0,90").split(",")]
    corner = float(sys.argv[4]) if len(sys.argv) > 4 else 0.3
    leak, hp = filters(corner)
    hp3 = lambda x: hp(hp(hp(x)))
    col = lambda rs, k: np.array([float(r[k]) for r in rs])
    tt = col(truth, "t_s")
    flow = np.degrees(np.column_stack([col(truth, "flow_rate_x"), col(truth, "flow_rate_y")]))
    rate = np.degrees(np.column_stack([col(truth, "p_rad_s"), col(truth, "q_rad_s")]))
    height = col(truth, "height_m")

    def seen(sig, te):
        i0, i1 = np.searchsorted(tt, te - 5 * TAU), np.searchsorted(tt, te)
        w = np.exp(-(te - tt[i0:i1]) / TAU)
        return (w[:, None] * sig[i0:i1]).sum(0) / w.sum()

    for ret, yaw in enumerate(yaws):
        s = [r for r in slow if int(r["retina"]) == ret and r["measured"] == "1"]
        te = col(s, "described_s") + TAU
        keep = (te > tt[0] + 3) & (te < tt[-1])
        s, te = [r for r, k in zip(s, keep) if k], te[keep]
        v = np.column_stack([col(s, "vx_dps"), col(s, "vy_dps")])
        f = np.array([seen(flow, t) for t in te])
        r = np.array([seen(rate, t) for t in te])
        ok = np.array([height[min(np.searchsorted(tt, t), len(tt) - 1)] > 1.0 for t in te])
        psi = math.radians(yaw)
        axes = [(math.sin(psi), -math.cos(psi)), (math.cos(psi), math.sin(psi))]
        for j, u in enumerate(axes):
            fj, rj, vj = f @ u, r @ u, v[:, j]
            gain = (vj[ok] @ fj[ok]) / (fj[ok] @ fj[ok])
            yb, fb, rb = hp3(vj), hp3(fj), hp3(rj)
            band = (yb[ok] @ fb[ok]) / (fb[ok] @ fb[ok])
            gyro = (yb[ok] @ rb[ok]) / (rb[ok] @ rb[ok])
            # The gyro calibration with the tilt's translation: fitted freely (G, c1, c2), or
            # with c2 fixed at −0.7·G·g/h (the height known; 0.7 for drag, from the truth).
            h1 = hp(rj)
            h2 = hp(h1)
            x = np.column_stack([hp(h2), leak(h2), leak(leak(h1))])
            free = np.linalg.lstsq(x[ok], yb[ok], rcond=None)[0][0]
            h_med = np.median([height[min(np.searchsorted(tt, t), len(tt) - 1)] for t in te[ok]])
            z = x[:, 0] - 0.7 * 9.81 / h_med * x[:, 2]
            fixed = (yb[ok] @ z[ok]) / (z[ok] @ z[ok])
            print(f"retina {ret} {'vx' if j == 0 else 'vy'}: gain {gain:.3f}, "
                  f"in the band {band:.3f}, band ratio to the rotation {gyro:.3f} "
                  f"(with the tilt term free {free:.3f}, fixed {fixed:.3f})")
            # What is left after the gain: its RMS, the part below CORNER_HZ (what a hold
            # integrates), against the rotation's and the true translation's RMS.
            err, trans = vj[ok] - gain * fj[ok], (fj - rj)[ok]
            low = lambda x: x - hp(x)
            print(f"    error rms {err.std():.2f} °/s (below {corner} Hz {low(err).std():.2f}); "
                  f"rotation rms {rj[ok].std():.2f}, translation rms {trans.std():.2f}; "
                  f"r(error, translation) below {corner} Hz "
                  f"{np.corrcoef(low(err), low(trans))[0, 1]:.2f}")
    # The truth alone: the tilt's translation in the band.
    grid = np.arange(tt[0] + 3, tt[-1], 0.02)
    on = lambda x: np.interp(grid, tt, x)
    up = np.interp(grid, tt, height) > 1.0
    for j, name in enumerate(("x", "y")):
        w, fl = on(rate[:, j]), on(flow[:, j])
        trans = hp3(fl - w)
        h1 = hp(w)
        h2 = hp(h1)
        x = np.column_stack([hp(h2), leak(h2), leak(leak(h1))])
        c, *_ = np.linalg.lstsq(x[up], trans[up], rcond=None)
        r2 = 1 - np.sum((trans[up] - x[up] @ c) ** 2) / np.sum(trans[up] ** 2)
        ratio = (hp3(fl)[up] @ x[up, 0]) / (x[up, 0] @ x[up, 0])
        g_h = -9.81 / np.median(np.interp(grid, tt, height)[up])
        print(f"truth {name}: translation = {c[0]:.3f}·ω + {c[1]:.3f}·∫ω + {c[2]:.3f}·∫∫ω "
              f"(R² {r2:.2f}; −g/h = {g_h:.2f}); total flow / rotation {ratio:.3f}")


if __name__ == "__main__":
    main()
