#!/usr/bin/env python3
"""Writes the seed corpora of the fuzz targets into seeds/<target>/ (committed; regenerate with
`.venv/bin/python bridge/fuzz/make_seeds.py` from the repository root, pymavlink needed).

Seeds are small valid inputs plus a few near-misses, so that the fuzzer starts from inputs that
reach deep into each parser instead of having to discover sync words, CRCs and headers."""
import math
import os
import struct

from pymavlink.dialects.v20 import common as mav

HERE = os.path.dirname(os.path.abspath(__file__))


def out(target, name, data):
    d = os.path.join(HERE, "seeds", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def crc16_ccitt_false(data):
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def board_frame(seq, t_us, codes, flags=0):
    body = struct.pack("<BBIQ12H", 1, flags, seq, t_us, *codes)
    return b"\xa5\x5a" + body + struct.pack("<H", crc16_ccitt_false(body))


def moving_codes(i, fe):
    # A sine grating drifting across the 12 pixels.
    return [int(512 + 300 * math.sin(0.9 * k - 2 * math.pi * 3.0 * i / fe)) for k in range(12)]


# Sensor-board frames (200 Hz: the targets size their buffers for ≤ 250 Hz): 1.5 s, a restart, garbage, a corrupt CRC, a glitch code.
clean = b"".join(board_frame(i, 5000 * i, moving_codes(i, 200), 1 if i == 0 else 0) for i in range(300))
out("frame_decoder", "clean_300", clean)
restart = clean[: 42 * 50] + board_frame(0, 5, moving_codes(0, 200), 1) + clean[42 * 51 : 42 * 120]
out("frame_decoder", "restart", restart)
bad = bytearray(clean[: 42 * 40])
bad[42 * 10 + 20] ^= 0x10
out("frame_decoder", "garbage_and_bad_crc", b"\x00\xa5\x13\xa5\x5a\x02" + bytes(bad))
out("frame_decoder", "glitch_code", board_frame(7, 7000, [1023] * 11 + [4000]) + board_frame(8, 7000, [0] * 12))

# Raw samples for the estimator: (u16 LE time step in µs, 12 bytes b/253), 200 Hz, a gap, a
# backwards-looking zero step, bad values (254 NaN, 255 out of range).
def sample(dt, vals):
    return struct.pack("<H", dt) + bytes(vals)


grating = b"".join(sample(5000, [min(253, c // 4) for c in moving_codes(i, 200)]) for i in range(300))
out("estimator_samples", "grating_300", grating)
out("estimator_samples", "gap_and_zero_steps", grating[: 14 * 40] + sample(60000, [100] * 12) + sample(0, [100] * 12) + grating[14 * 40 : 14 * 120])
out("estimator_samples", "bad_values", b"".join(sample(1000, [254 if k == i % 12 else 255 if k == 3 else 120 for k in range(12)]) for i in range(40)))

# Replay files (spec: t_s,p0..p11[,extra columns]).
head = "t_s," + ",".join(f"p{k}" for k in range(12))
rows = "\n".join(
    f"{i / 200:.6f}," + ",".join(f"{c / 1023:.6f}" for c in moving_codes(i, 200)) for i in range(300)
)
out("replay_rows", "clean_300", (head + "\n" + rows + "\n").encode())
out(
    "replay_rows",
    "gyro_and_errors",
    (
        head
        + ",gyro_x_dps,gyro_y_dps\n0.000000,"
        + ",".join(["0.5"] * 12)
        + ",1.5,-2\n0.001000,"
        + ",".join(["0.5"] * 12)
        + ",nan,3\n0.001000,"
        + ",".join(["0.5"] * 12)
        + ",0,0\n# late comment\n0.002,1.5,"
        + ",".join(["0.5"] * 11)
        + ",0,0\n"
    ).encode(),
)
out("replay_rows", "bom_crlf", ("\ufeff" + head + "\r\n0.1," + ",".join(["0.25"] * 12) + "\r\n").encode())

# Inbound MAVLink: what an autopilot or a ground station sends us.
m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
msgs = [
    m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0),
    m.command_long_encode(1, 192, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100, 20000, 0, 0, 0, 0, 0),
    m.command_long_encode(1, 192, mav.MAV_CMD_REQUEST_MESSAGE, 0, 100, 0, 0, 0, 0, 0, 0),
    m.command_long_encode(0, 0, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 106, -1, 0, 0, 0, 0, 0),
    m.attitude_encode(1000, 0.01, -0.02, 0.0, 0.1, -0.2, 0.05),
    m.highres_imu_encode(2_000_000, 0, 0, 9.8, 0.1, 0.2, 0.3, 0, 0, 0, 0, 0, 0, 0, 0xFFFF),
    m.scaled_imu_encode(3000, 0, 0, 1000, 100, -200, 50, 0, 0, 0),
    m.distance_sensor_encode(4000, 10, 400, 150, 0, 0, 25, 0),
    m.param_request_list_encode(1, 192),
    m.param_request_read_encode(1, 192, b"TF_RATE", -1),
    m.param_request_read_encode(1, 192, b"", 4),
    m.param_set_encode(1, 192, b"TF_RATE", 50.0, mav.MAV_PARAM_TYPE_REAL32),
    m.param_set_encode(1, 192, b"TF_MIN_QUAL", 20.5, mav.MAV_PARAM_TYPE_INT32),
    m.param_set_encode(1, 192, b"TF_MSGS", 5, mav.MAV_PARAM_TYPE_INT32),
    m.param_set_encode(1, 192, b"TF_YAW2", -45.0, mav.MAV_PARAM_TYPE_REAL32),
    m.file_transfer_protocol_encode(0, 1, 192, bytes([0, 0, 0, 4, 15, 0, 0, 0, 0, 0, 0, 0]) + b"@PARAM/param.pck" + bytes(223)),
]
stream = b"".join(x.pack(m) for x in msgs)
out("inbound_mavlink", "autopilot_mix", stream)
out("inbound_mavlink", "junk_between", b"\xfd\x01\x00" + stream[:30] + b"\xfe\x09" + stream)
m1 = mav.MAVLink(None, srcSystem=255, srcComponent=190)
m1.WIRE_PROTOCOL_VERSION = "1.0"
out("inbound_mavlink", "v1_heartbeat", m1.heartbeat_encode(6, 8, 0, 0, 0).pack(m1))
ms = mav.MAVLink(None, srcSystem=255, srcComponent=190)
ms.signing.secret_key = bytes(range(32))
ms.signing.link_id = 1
ms.signing.timestamp = 1
ms.signing.sign_outgoing = True
out("inbound_mavlink", "signed_command", ms.command_long_encode(1, 192, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100, 50000, 0, 0, 0, 0, 0).pack(ms))
# With the fuzz target's key (a leading "S" turns signing on in the target): signed with it, with
# another key, replayed, unsigned, and a stream that starts a day old.
import hashlib  # noqa: E402

fk = mav.MAVLink(None, srcSystem=255, srcComponent=190)
fk.signing.secret_key = hashlib.sha256(b"totflow fuzz key").digest()
fk.signing.link_id = 2
fk.signing.timestamp = (1_780_000_000 - 1_420_070_400) * 100_000
fk.signing.sign_outgoing = True
good = fk.param_set_encode(1, 192, b"TF_RATE", 20.0, mav.MAV_PARAM_TYPE_REAL32).pack(fk)
cmd = fk.command_long_encode(1, 192, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100, 50000, 0, 0, 0, 0, 0).pack(fk)
old = mav.MAVLink(None, srcSystem=255, srcComponent=191)
old.signing.secret_key = fk.signing.secret_key
old.signing.link_id = 3
old.signing.timestamp = fk.signing.timestamp - 86_400 * 100_000
old.signing.sign_outgoing = True
stale = old.param_request_list_encode(1, 192).pack(old)
unsigned = m.param_set_encode(1, 192, b"TF_RATE", 10.0, mav.MAV_PARAM_TYPE_REAL32).pack(m)
out("inbound_mavlink", "signing_mix", b"S" + good + cmd + good + stale + unsigned + ms.param_request_list_encode(1, 192).pack(ms))

# Configuration files.
out(
    "config_file",
    "full",
    b'''source = ["sim:square", "replay:flight.csv"]
mount_yaw = [0.0, 90.0]
out = ["udpout:127.0.0.1:14550", "serial:/dev/ttyAMA0:921600"]
rate = 50
method = "hybrid"
messages = "flow,rad,heartbeat"
sysid = 1
compid = 192
params = "/var/lib/totflow/params.toml"
signing_key = "/etc/totflow/key"
speed = "max"
duration = 10.5
strict = false
fail_fast = true
min_quality = 30
''',
)
out("config_file", "bad_types", b'rate = "fast"\nsource = 3\nmethod = "psychic"\nmount_yaw = 1e400\n')
out("config_file", "empty", b"")
print("seeds written to", os.path.join(HERE, "seeds"))
