"""Reads pvfleet's Modbus TCP registers with pymodbus and checks them against the HTTP
SCADA summary (docs/SCADA.md has the register map).

Usage: modbus_read.py HOST PORT UNIT SUMMARY.json
"""
import json
import sys

from pymodbus.client import ModbusTcpClient


def u32(r, i):
    return (r[i] << 16) | r[i + 1]


def s16(v):
    return v - 65536 if v >= 32768 else v


def main():
    host, port, unit, summary_path = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    s = json.load(open(summary_path))
    c = ModbusTcpClient(host, port=port, timeout=5)
    if not c.connect():
        sys.exit(f"modbus: cannot connect to {host}:{port}")
    kw = {"device_id": unit}
    try:
        h = c.read_holding_registers(0, count=16, **kw)
    except TypeError:  # pymodbus < 3.9 calls the unit `slave`
        kw = {"slave": unit}
        h = c.read_holding_registers(0, count=16, **kw)
    i = c.read_input_registers(0, count=16, **kw)
    by_class = c.read_holding_registers(100, count=100, **kw)
    inv = c.read_holding_registers(16, count=4, **kw)
    n_blocks = min(len(s["inverters"]), 7)
    blocks = c.read_holding_registers(200, count=max(16 * n_blocks, 1), **kw)
    bad = c.read_holding_registers(200 + 512 * 16 - 10, count=20, **kw)
    c.close()
    for name, r in [("holding", h), ("input", i), ("by class", by_class), ("inverter", inv),
                    ("inverter blocks", blocks)]:
        if r.isError():
            sys.exit(f"modbus: reading the {name} registers failed: {r}")
    h, i, inv, blocks = h.registers, i.registers, inv.registers, blocks.registers

    def block(k):
        b = blocks[16 * k:16 * k + 16]
        name = b"".join(v.to_bytes(2, "big") for v in b[:8]).rstrip(b"\0").decode()
        return [name, b[8], b[9], b[10], b[11], u32(b, 12)]

    def rollup(r):
        sev = r["by_severity"]
        return [r["inverter"].encode()[:16].decode(errors="ignore"), r["open"], sev["none"],
                sev["thermal"], sev["safety"], round(r["affected_kw"] * 10)]

    checks = [
        ("map version", h[0], 2),
        ("inverters, blocks, base, size", inv, [len(s["inverters"]), min(len(s["inverters"]), 512), 200, 16]),
        ("status", h[1], 1),
        ("open_alarms", h[8], s["open_alarms"]),
        ("open_none", h[9], s["open_none"]),
        ("open_thermal", h[10], s["open_thermal"]),
        ("open_safety", h[11], s["open_safety"]),
        ("last_seq", u32(h, 4), s["last_seq"]),
        ("highest_temp_c x10", s16(h[12]),
         -32768 if s["highest_temp_c"] is None else round(s["highest_temp_c"] * 10)),
        ("affected_kw x10", u32(h, 14), round(s["affected_kw"] * 10)),
        ("input = holding", i[8:16], h[8:16]),
        ("sum by class", sum(by_class.registers), s["open_alarms"]),
        ("past the map is an exception", bad.isError(), True),
    ] + [(f"inverter block {k}", block(k), rollup(s["inverters"][k])) for k in range(n_blocks)]
    if s["open_alarms"] == 0:
        sys.exit("modbus: the summary has no open alarms, nothing to compare")
    failed = [f"{n}: registers {got!r}, expected {want!r}" for n, got, want in checks if got != want]
    if abs(u32(h, 2) - s["heartbeat"]) > 60:
        failed.append(f"heartbeat {u32(h, 2)} far from {s['heartbeat']}")
    if failed:
        sys.exit("modbus: " + "; ".join(failed))
    print(f"  pymodbus: {len(checks) + 1} checks of unit {unit} passed "
          f"({h[8]} open alarms, last_seq {u32(h, 4)})")


if __name__ == "__main__":
    main()
