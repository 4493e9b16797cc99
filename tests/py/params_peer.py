"""A pymavlink ground station for the parameter and signing end-to-end tests (tests/params_signing.rs).

params_peer.py params PORT
    Listens on 127.0.0.1:PORT (totflow sends there with udpout), asks for the parameter list, sets
    TF_RATE to 50, measures the OPTICAL_FLOW rate from the messages' own time_usec for 2 s, then
    tries out-of-range and non-integer values and a name totflow does not have. Prints JSON.

params_peer.py read PORT NAME
    Reads one parameter by name (PARAM_REQUEST_READ) and measures the OPTICAL_FLOW rate for 2 s.

params_peer.py signing PORT PASSPHRASE
    totflow runs with --signing-key (the passphrase's SHA-256 is the key). Checks that its frames
    are signed with the key (pymavlink verifies every one), then sends SET_MESSAGE_INTERVAL
    (OPTICAL_FLOW at 10 Hz) unsigned, signed with a wrong key, and signed with the key, and a
    PARAM_SET unsigned and signed; reports what was answered and the rates measured after each.
    Prints JSON, with the signature timestamps of the first and last frames received.

params_peer.py first_timestamp PORT
    The signature timestamp of the first signed frame received (no key: just reads it).
"""
import hashlib
import json
import os
import struct
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

COMPID = 192


def connect(port, key=None):
    m = mavutil.mavlink_connection("udpin:127.0.0.1:%d" % port, source_system=255, source_component=190)
    if key is not None:
        m.setup_signing(key, sign_outgoing=True, link_id=1)
    hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
    if hb is None:
        raise SystemExit("no HEARTBEAT from totflow within 15 s")
    return m, hb


def sig_timestamp(msg):
    """The signature timestamp of a received frame (from its bytes: pymavlink marks a frame signed
    only when it verified it), None when it has no signature."""
    buf = bytes(msg.get_msgbuf())
    if len(buf) < 25 or buf[0] != 0xFD or not buf[2] & 1:
        return None
    return int.from_bytes(buf[-12:-6], "little")


def rate(m, secs):
    """OPTICAL_FLOW rate over `secs` of wall time: 1 / the median step of time_usec (the schedule's
    own clock; a slot skipped while totflow was descheduled does not count)."""
    end = time.time() + secs
    ts = []
    while time.time() < end:
        f = m.recv_match(type="OPTICAL_FLOW", blocking=True, timeout=0.5)
        if f is not None:
            ts.append(f.time_usec)
    steps = sorted(b - a for a, b in zip(ts, ts[1:]))
    if len(steps) < 3:
        return 0.0
    return 1e6 / steps[len(steps) // 2]


def drain(m, secs):
    end = time.time() + secs
    while time.time() < end:
        m.recv_match(blocking=True, timeout=0.05)


def param_values(m, secs, want=None):
    out = []
    end = time.time() + secs
    while time.time() < end:
        v = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if v is None:
            continue
        out.append({"id": v.param_id, "value": v.param_value, "type": v.param_type, "index": v.param_index,
                    "count": v.param_count, "src": [v.get_srcSystem(), v.get_srcComponent()]})
        if want is not None and len(out) >= want:
            break
    return out


def set_param(m, name, value):
    m.mav.param_set_send(1, COMPID, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    return param_values(m, 1.5, want=1)


def cmd_params(port):
    m, hb = connect(port)
    res = {"heartbeat_src": [hb.get_srcSystem(), hb.get_srcComponent()]}
    drain(m, 0.3)
    m.mav.param_request_list_send(1, COMPID)
    res["list"] = param_values(m, 2.0)
    res["set_rate"] = set_param(m, "TF_RATE", 50.0)
    drain(m, 0.2)
    res["rate_after_set"] = rate(m, 2.0)
    res["set_rate_too_high"] = set_param(m, "TF_RATE", 5000.0)
    res["set_qual_fraction"] = set_param(m, "TF_MIN_QUAL", 20.5)
    res["set_unknown"] = set_param(m, "TF_NOPE", 1.0)
    res["set_min_qual"] = set_param(m, "TF_MIN_QUAL", 30.0)
    print(json.dumps(res))


def cmd_read(port, name):
    m, _ = connect(port)
    drain(m, 0.3)
    m.mav.param_request_read_send(1, COMPID, name.encode(), -1)
    res = {"read": param_values(m, 1.5, want=1)}
    res["rate"] = rate(m, 2.0)
    print(json.dumps(res))


def ack(m, secs=1.0):
    a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=secs)
    return None if a is None else {"command": a.command, "result": a.result}


def cmd_signing(port, passphrase):
    key = hashlib.sha256(passphrase.encode()).digest()
    m, hb = connect(port, key)
    res = {"first_ts": sig_timestamp(hb), "heartbeat_signed": hb.get_signed()}
    # Every frame verified by pymavlink with the key (a bad one would be counted and dropped).
    n = 0
    end = time.time() + 1.0
    while time.time() < end:
        f = m.recv_match(blocking=True, timeout=0.2)
        if f is not None and f.get_type() != "BAD_DATA":
            n += 1
            res["all_signed"] = res.get("all_signed", True) and f.get_signed()
    res["frames_1s"] = n
    # Unsigned: the same connection with signing off for the one send.
    def send_unsigned(fn):
        m.mav.signing.sign_outgoing = False
        fn()
        m.mav.signing.sign_outgoing = True

    send_unsigned(lambda: m.mav.command_long_send(1, COMPID, 511, 0, 100, 100000, 0, 0, 0, 0, 0))
    res["unsigned_ack"] = ack(m)
    res["rate_after_unsigned"] = rate(m, 1.5)
    # Signed with another key.
    good = m.mav.signing.secret_key
    m.mav.signing.secret_key = hashlib.sha256(b"not the key at all").digest()
    m.mav.command_long_send(1, COMPID, 511, 0, 100, 100000, 0, 0, 0, 0, 0)
    m.mav.signing.secret_key = good
    res["forged_ack"] = ack(m)
    res["rate_after_forged"] = rate(m, 1.5)
    # Signed with the key.
    m.mav.command_long_send(1, COMPID, 511, 0, 100, 100000, 0, 0, 0, 0, 0)
    res["signed_ack"] = ack(m)
    res["rate_after_signed"] = rate(m, 2.5)
    # Parameters: unsigned refused, signed taken.
    send_unsigned(lambda: m.mav.param_set_send(1, COMPID, b"TF_MIN_QUAL", 40.0, mavutil.mavlink.MAV_PARAM_TYPE_INT32))
    res["unsigned_param"] = param_values(m, 1.0, want=1)
    m.mav.param_set_send(1, COMPID, b"TF_MIN_QUAL", 40.0, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    res["signed_param"] = param_values(m, 1.0, want=1)
    last = None
    end = time.time() + 0.5
    while time.time() < end:
        f = m.recv_match(blocking=True, timeout=0.1)
        if f is not None and f.get_signed():
            last = sig_timestamp(f)
    res["last_ts"] = last
    s = m.mav.signing
    res["goodsig"] = s.goodsig_count
    res["badsig"] = s.badsig_count
    res["unsigned"] = s.unsigned_count
    print(json.dumps(res))


def cmd_first_timestamp(port):
    m = mavutil.mavlink_connection("udpin:127.0.0.1:%d" % port, source_system=255, source_component=190)
    f = m.recv_match(blocking=True, timeout=15)
    ts = None if f is None else sig_timestamp(f)
    print(json.dumps({"signed": ts is not None, "ts": ts}))


if __name__ == "__main__":
    a = sys.argv[1:]
    if a[0] == "params":
        cmd_params(int(a[1]))
    elif a[0] == "read":
        cmd_read(int(a[1]), a[2])
    elif a[0] == "signing":
        cmd_signing(int(a[1]), a[2])
    elif a[0] == "first_timestamp":
        cmd_first_timestamp(int(a[1]))
    else:
        raise SystemExit("unknown command " + a[0])
