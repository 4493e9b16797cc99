#!/usr/bin/env python3
"""How well the flow an autopilot forwarded follows the true translation, from `fly --report`.

Usage: translation_lag.py REPORT_DIR T0 T1 [MISSION-SENSOR]   (needs numpy)

Reads REPORT_DIR/<m>.csv (t_s, true_flow_x/y, our_flow_x/y: the flow the autopilot forwarded)
and REPORT_DIR/<m>-poses.csv (the true body rates p, q), puts both on a 10 ms grid over
[T0, T1] s, takes the rotation out (a rotation's body flow is the body rates, mavlink.md) and
prints per axis: the lag (0–590 ms) at which our translation best correlates with the true one,
that correlation r, the regression gain, the RMS of the true translation and of our error, and
the error's correlation with the body rate (rotation leaking into the translation).
"""
import csv
import sys

import numpy as np


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def main():
    d, t0, t1 = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    m = sys.argv[4] if len(sys.argv) > 4 else "hold-totflow"
    poses = rows(f"{d}/{m}-poses.csv")
    track = rows(f"{d}/{m}.csv")
    col = lambda rs, k: np.array([float(r[k]) for r in rs])
    grid = np.arange(t0, t1, 0.01)
    pt = col(poses, "t_s")
    t = col(track, "t_s")

    def on_grid(a):
        ok = np.isfinite(a)
        return np.interp(grid, t[ok], a[ok])

    for axis, rate in (("x", "p"), ("y", "q")):
        r = np.interp(grid, pt, col(poses, rate))
        true = on_grid(col(track, f"true_flow_{axis}")) - r
        ours = on_grid(col(track, f"our_flow_{axis}")) - r
        best = max(
            range(60),
            key=lambda k: np.corrcoef(true[: len(true) - k], ours[k:])[0, 1],
        )
        a, b = true[: len(true) - best], ours[best:]
        err = ours - true
        print(
            f"{axis}: lag {best * 10} ms r {np.corrcoef(a, b)[0, 1]:.2f} "
            f"gain {np.dot(a, b) / np.dot(a, a):.2f}; rms true {np.std(true):.3f} "
            f"rms error {np.std(err):.3f} rad/s; corr(error, rate) {np.corrcoef(err, r)[0, 1]:.2f}"
        )


if __name__ == "__main__":
    main()
