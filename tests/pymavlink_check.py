"""Independent cross-check of the daemon's MAVLink output with pymavlink.

Acts as a mock autopilot on 127.0.0.1 (OS-chosen port, printed as the first stdout
line "PORT <n>"): sends HEARTBEAT, TIMESYNC requests and ATTITUDE_QUATERNION to the peer
that talks to it, decodes everything the daemon sends with pymavlink (CRC-checked), checks
every field, and prints one JSON line per received message ({"hex": raw bytes, "fields":
decoded}) so the Rust test can decode the same bytes with rust-mavlink and compare.
Exit status 0 when all checks pass.
"""
import json
import math
import os
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

DURATION_S = float(sys.argv[1]) if len(sys.argv) > 1 else 4.0

sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(("127.0.0.1", 0))
sock.settimeout(0.01)
print("PORT", sock.getsockname()[1], flush=True)

tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
rx = mavlink2.MAVLink(None)
rx.robust_parsing = False
t0 = time.monotonic()
peer = None
next_hb = next_ts = next_att = 0.0
got = {"HEARTBEAT": 0, "VISION_POSITION_ESTIMATE": 0, "TIMESYNC": 0, "COMMAND_LONG": 0}
errors = []
last_usec = 0
deadline = t0 + DURATION_S + 10.0


def fail(msg):
    errors.append(msg)


while True:
    now = time.monotonic()
    if now > deadline or (now - t0 > DURATION_S and got["VISION_POSITION_ESTIMATE"] >= 20):
        break
    if peer is not None:
        if now >= next_hb:
            next_hb = now + 1.0
            sock.sendto(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx), peer)  # QUADROTOR, PX4
        if now >= next_ts:
            next_ts = now + 0.05
            sock.sendto(tx.timesync_encode(0, int((now - t0) * 1e9)).pack(tx), peer)
        if now >= next_att:
            next_att = now + 0.02
            sock.sendto(tx.attitude_quaternion_encode(int((now - t0) * 1e3), 1, 0, 0, 0, 0, 0, 0).pack(tx), peer)
    try:
        data, addr = sock.recvfrom(4096)
    except socket.timeout:
        continue
    peer = addr
    try:
        msgs = rx.parse_buffer(data) or []
    except mavlink2.MAVError as e:
        fail(f"pymavlink refused a datagram: {e}")
        continue
    for m in msgs:
        name = m.get_type()
        hdr = m.get_header()
        if (m.get_srcSystem(), m.get_srcComponent()) != (1, 197):
            fail(f"{name}: ids {m.get_srcSystem()}/{m.get_srcComponent()}")
        if len(m.get_msgbuf()) != hdr.mlen + 12 or m.get_signed():
            fail(f"{name}: frame length {len(m.get_msgbuf())} for payload {hdr.mlen} (unsigned v2)")
        got[name] = got.get(name, 0) + 1
        if name == "HEARTBEAT":
            if m.type != mavlink2.MAV_TYPE_ONBOARD_CONTROLLER or m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                fail(f"HEARTBEAT type/autopilot {m.type}/{m.autopilot}")
            if m.system_status != mavlink2.MAV_STATE_ACTIVE or m.mavlink_version != 3:
                fail("HEARTBEAT status/version")
        elif name == "VISION_POSITION_ESTIMATE":
            if not all(math.isfinite(v) for v in (m.x, m.y, m.z)):
                fail("VPE position not finite")
            if not all(math.isnan(v) for v in (m.roll, m.pitch, m.yaw)):
                fail("VPE orientation should be NaN (unknown)")
            c = list(m.covariance)
            if len(c) != 21:
                fail("VPE covariance length")
            pos = {0, 1, 2, 6, 7, 11}
            for i, v in enumerate(c):
                if i in pos and not math.isfinite(v):
                    fail(f"VPE cov[{i}] not finite")
                if i not in pos and not math.isnan(v):
                    fail(f"VPE cov[{i}] should be NaN")
            if not (c[0] > 0 and c[6] > 0 and c[11] > 0):
                fail("VPE variances not positive")
            if c[1] ** 2 > c[0] * c[6] * (1 + 1e-5) or c[2] ** 2 > c[0] * c[11] * (1 + 1e-5):
                fail("VPE covariance not positive semi-definite")
            if m.reset_counter < 1:
                fail("VPE reset_counter")
            if m.usec <= last_usec:
                fail("VPE usec not increasing")
            last_usec = m.usec
            if m.z > 0.5:
                fail(f"VPE z = {m.z}: NED down should be negative in flight")
        elif name == "TIMESYNC":
            if m.tc1 <= 0:
                fail("TIMESYNC answer tc1 <= 0")
            if m.ts1 <= 0 or m.ts1 > int((time.monotonic() - t0) * 1e9):
                fail("TIMESYNC answer ts1 not our request time")
        elif name == "STATUSTEXT":
            # the pilot's notices (src/daemon/pilot.rs): a known severity, a non-empty text
            if m.severity > mavlink2.MAV_SEVERITY_DEBUG or not m.text.startswith("tetherloc"):
                fail(f"STATUSTEXT severity {m.severity} text {m.text!r}")
        elif name == "COMMAND_LONG":
            if m.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL or m.param1 != 31:
                fail("COMMAND_LONG is not SET_MESSAGE_INTERVAL(ATTITUDE_QUATERNION)")
            if abs(m.param2 - 20000) > 1e-3 or m.target_system != 1:
                fail("SET_MESSAGE_INTERVAL interval/target")
        fields = {k: v for k, v in m.to_dict().items() if k != "mavpackettype"}
        fields = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in fields.items()}
        print(json.dumps({"type": name, "seq": hdr.seq, "hex": m.get_msgbuf().hex(), "fields": fields}).replace("NaN", "null"), flush=True)

for name in ("HEARTBEAT", "VISION_POSITION_ESTIMATE", "TIMESYNC", "COMMAND_LONG"):
    if got.get(name, 0) == 0:
        fail(f"no {name} received")
print("SUMMARY", json.dumps({"got": got, "errors": errors[:20]}), flush=True)
sys.exit(1 if errors else 0)
