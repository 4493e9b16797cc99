#!/usr/bin/env python3
"""How far a replayed flight's flow would carry an EKF off the true position, axis by axis.

Usage: dead_reckon.py FUSED.csv TRUTH.csv [MIN_HEIGHT_M]   (standard library only)

FUSED.csv is `totflow --fused` of a replay, TRUTH.csv the `totflow-hil sim --truth-columns` truth
of the same run, e.g. for a flown hold:

    totflow-hil sim --scenario hover --poses DIR/hold-totflow-poses.csv \
        --out r0.csv --out r1.csv --truth truth.csv --truth-columns
    totflow --source replay:r0.csv --source replay:r1.csv --mount-yaw 0,90 --speed max \
        --fused fused.csv
    python3 hil/tools/dead_reckon.py fused.csv truth.csv

The truth (flow_rate_x/y, height_m) is interpolated at each message's time; only messages with the
vehicle above MIN_HEIGHT_M (default 1 m) count. Per axis it prints, over the valid messages
(flow_quality > 0): the error RMS (rad/s), the regression gain of ours on the truth and their
correlation r; and the dead-reckoning error, the largest |∫(ours − true)·h dt| over the flight (m):
how far a position integrated from our flow alone would be from one integrated from the true flow
(an invalid message adds nothing: the EKF coasts on its inertial sensors then). Last, the share of
messages that were valid.
"""
import bisect
import csv
import math
import sys


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def main(argv):
    if len(argv) not in (3, 4):
        sys.exit(__doc__)
    fused, truth = rows(argv[1]), rows(argv[2])
    min_h = float(argv[3]) if len(argv) == 4 else 1.0
    for name, table, cols in (
        (argv[1], fused, ("t_s", "flow_rate_x", "flow_rate_y", "flow_quality")),
        (argv[2], truth, ("t_s", "flow_rate_x", "flow_rate_y", "height_m")),
    ):
        missing = [c for c in cols if not table or c not in table[0]]
        if missing:
            sys.exit(f"{name}: no rows, or no column {', '.join(missing)}")
    tt = [float(r["t_s"]) for r in truth]

    def truth_at(t):
        i = bisect.bisect_left(tt, t)
        if i <= 0 or i >= len(tt) or tt[i] <= tt[i - 1]:
            return None
        a, b = truth[i - 1], truth[i]
        w = (t - tt[i - 1]) / (tt[i] - tt[i - 1])
        return [float(a[k]) * (1 - w) + float(b[k]) * w for k in ("flow_rate_x", "flow_rate_y", "height_m")]

    pts = []
    for r in fused:
        t = float(r["t_s"])
        tv = truth_at(t)
        if tv is None or tv[2] < min_h:
            continue
        pts.append((t, float(r["flow_rate_x"]), float(r["flow_rate_y"]), int(r["flow_quality"]) > 0, tv))
    if len(pts) < 2:
        sys.exit(f"fewer than 2 messages above {min_h} m")
    out = []
    for ax in (0, 1):
        err, ours, true = [], [], []
        dr, dr_max, prev = 0.0, 0.0, None
        for t, x, y, valid, tv in pts:
            o = (x, y)[ax]
            if prev is not None and valid:
                dr += (o - tv[ax]) * tv[2] * (t - prev)
                dr_max = max(dr_max, abs(dr))
            prev = t
            if valid:
                err.append(o - tv[ax])
                ours.append(o)
                true.append(tv[ax])
        if not err:
            out.append(f"{'xy'[ax]}: no valid message")
            continue
        n = len(err)
        rms = math.sqrt(sum(e * e for e in err) / n)
        mt, mo = sum(true) / n, sum(ours) / n
        sxy = sum((a - mt) * (b - mo) for a, b in zip(true, ours))
        sxx = sum((a - mt) ** 2 for a in true)
        syy = sum((b - mo) ** 2 for b in ours)
        gain = sxy / sxx if sxx > 0 else float("nan")
        r = sxy / math.sqrt(sxx * syy) if sxx > 0 and syy > 0 else float("nan")
        out.append(f"{'xy'[ax]}: rms {rms:.4f} rad/s gain {gain:.2f} r {r:.2f} dead-reckoning {dr_max:.2f} m")
    valid = sum(1 for p in pts if p[3]) / len(pts)
    print(" | ".join(out) + f" | valid {100 * valid:.1f} %")


if __name__ == "__main__":
    try:
        main(sys.argv)
    except (ValueError, KeyError) as e:
        sys.exit(f"a row that does not parse ({e}): expected `totflow --fused` and `--truth-columns` files")
    except OSError as e:
        sys.exit(str(e))
