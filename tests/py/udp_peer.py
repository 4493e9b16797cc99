"""An independent MAVLink peer for the end-to-end tests, built on pymavlink.

udp_peer.py listen PORT SECONDS [COMMANDS_AT]
    Binds 127.0.0.1:PORT, decodes everything totflow sends for SECONDS and,
    if COMMANDS_AT is given, at that many seconds after the first frame sends
    SET_MESSAGE_INTERVAL(106 -> 50 Hz), MAV_CMD_COMPONENT_ARM_DISARM (which
    totflow does not support) and REQUEST_MESSAGE(HEARTBEAT) to the address
    the frames came from. Prints one JSON object with the fields of `decode`
    (per type, e.g. types.OPTICAL_FLOW_RAD.time_usec) and, under "arrivals",
    each message's arrival time (s after the first frame, this host's
    monotonic clock), per type, in the same order as those field lists.

udp_peer.py hostile PORT SECONDS
    Binds 127.0.0.1:PORT and, as the autopilot (sysid 1, compid 1), answers the first frame with a
    hostile or broken peer's inputs, over and over: ATTITUDE with NaN / +inf / 1e30 rates,
    HIGHRES_IMU with NaN / -inf gyros, SCALED_IMU at +-32767 mrad/s, ATTITUDE with +-1e30 rates,
    DISTANCE_SENSOR at 0 cm, 65535 cm and with min > max. Prints every OPTICAL_FLOW /
    OPTICAL_FLOW_RAD field it received as JSON (non-finite values as strings).

udp_peer.py decode FILE [tlog]
    Decodes a raw MAVLink file (or a .tlog with 8-byte timestamps) and prints
    per-type counts, header ids and a few fields as JSON.
"""
import json
import os
import socket
import struct
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav2  # noqa: E402


def summarise(msgs, errors):
    out = {"errors": errors, "types": {}, "ids": sorted({(m.get_srcSystem(), m.get_srcComponent()) for m in msgs})}
    for m in msgs:
        t = m.get_type()
        d = out["types"].setdefault(t, {"n": 0, "mavlink2": 0})
        d["n"] += 1
        d["mavlink2"] += int(m.get_header().incompat_flags is not None and m.get_msgbuf()[0] == 0xFD)
        if t == "OPTICAL_FLOW":
            d.setdefault("flow_rate_x", []).append(m.flow_rate_x)
            d.setdefault("flow_rate_y", []).append(m.flow_rate_y)
            d.setdefault("flow_y", []).append(m.flow_y)
            d.setdefault("quality", []).append(m.quality)
            d.setdefault("time_usec", []).append(m.time_usec)
        if t == "OPTICAL_FLOW_RAD":
            d.setdefault("time_usec", []).append(m.time_usec)
            d.setdefault("integration_time_us", []).append(m.integration_time_us)
            d.setdefault("integrated_y", []).append(m.integrated_y)
    return out


def decode(path, tlog):
    data = open(path, "rb").read()
    p = mav2.MAVLink(None)
    p.robust_parsing = True
    msgs, stamps = [], []
    if tlog:
        i = 0
        while i + 8 <= len(data):
            (ts,) = struct.unpack(">Q", data[i : i + 8])
            i += 8
            got = None
            while got is None and i < len(data):
                got = p.parse_char(data[i : i + 1])
                i += 1
            if got is not None and got.get_type() != "BAD_DATA":
                msgs.append(got)
                stamps.append(ts)
    else:
        msgs = [m for m in (p.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
    bad = p.total_receive_errors
    out = summarise(msgs, bad)
    out["tlog_stamps_nondecreasing"] = all(a <= b for a, b in zip(stamps, stamps[1:]))
    out["n_stamps"] = len(stamps)
    print(json.dumps(out))


def listen(port, seconds, commands_at):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.05)
    p = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    p.robust_parsing = True
    arrivals = {}
    acks = []
    peer = None
    t_first = None
    sent = False
    msgs = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data, peer = s.recvfrom(4096)
        except socket.timeout:
            data = b""
        now = time.monotonic()
        for m in p.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            if t_first is None:
                t_first = now
            msgs.append(m)
            arrivals.setdefault(m.get_type(), []).append(now - t_first)
            if m.get_type() == "COMMAND_ACK":
                acks.append({"command": m.command, "result": m.result, "t": now - t_first})
        if commands_at is not None and not sent and t_first is not None and now - t_first >= commands_at and peer:
            sent = True
            out = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
            for args in [
                (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 106, 20000),
                (mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0),
                (mav2.MAV_CMD_REQUEST_MESSAGE, 0, 0),
            ]:
                msg = out.command_long_encode(1, 192, args[0], 0, args[1], args[2], 0, 0, 0, 0, 0)
                s.sendto(msg.pack(out), peer)
    res = summarise(msgs, p.total_receive_errors)
    res["arrivals"] = arrivals
    res["acks"] = acks
    print(json.dumps(res))


def hostile(port, seconds):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.02)
    p = mav2.MAVLink(None)
    p.robust_parsing = True
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    nan, inf = float("nan"), float("inf")
    t_ms = [0]

    def bad_inputs():
        t_ms[0] += 10
        t = t_ms[0]
        down = mav2.MAV_SENSOR_ROTATION_PITCH_270
        return [
            ap.attitude_encode(t, 0, 0, 0, nan, inf, 1e30),
            ap.highres_imu_encode(t * 1000, 0, 0, 0, nan, -inf, nan, 0, 0, 0, 0, 0, 0, 0, 0),
            ap.scaled_imu_encode(t, 0, 0, 0, 32767, -32767, 32767, 0, 0, 0),
            ap.attitude_encode(t + 1, 0, 0, 0, 1e30, -1e30, 1e30),
            ap.distance_sensor_encode(t, 10, 400, 0, 0, 0, down, 0),
            ap.distance_sensor_encode(t, 10, 65535, 65535, 0, 0, down, 0),
            ap.distance_sensor_encode(t, 400, 10, 150, 0, 0, down, 0),
        ]

    fields = {"OPTICAL_FLOW": ["flow_rate_x", "flow_rate_y", "flow_comp_m_x", "flow_comp_m_y", "ground_distance", "flow_x", "flow_y", "quality"],
              "OPTICAL_FLOW_RAD": ["integrated_x", "integrated_y", "distance", "integration_time_us", "quality"]}
    got = {k: [] for k in fields}
    peer = None
    sent = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data, peer = s.recvfrom(4096)
        except socket.timeout:
            data = b""
        for m in p.parse_buffer(data) or []:
            t = m.get_type()
            if t in fields:
                got[t].append({f: (v if v == v and abs(v) != inf else repr(v)) for f in fields[t] for v in [getattr(m, f)]})
        if peer is not None:
            for msg in bad_inputs():
                s.sendto(msg.pack(ap), peer)
                sent += 1
    print(json.dumps({"sent": sent, "errors": p.total_receive_errors, "messages": got}))


if __name__ == "__main__":
    if sys.argv[1] == "decode":
        decode(sys.argv[2], len(sys.argv) > 3 and sys.argv[3] == "tlog")
    elif sys.argv[1] == "hostile":
        hostile(int(sys.argv[2]), float(sys.argv[3]))
    else:
        listen(int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]) if len(sys.argv) > 4 else None)
