"""Writes configs/cia402/spray_cia402.eds, the object dictionary of the virtual CiA 402 drive.

Run after changing the object list: ``.venv/bin/python tools/make_cia402_eds.py``.
"""

from __future__ import annotations

from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "configs" / "cia402" / "spray_cia402.eds"
U8, U16, U32, I8, I16, I32 = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004

# index: (name, type, access, default, pdo-mappable)
VARS = {
    0x1000: ("Device type", U32, "ro", "0x00020192", 0),
    0x1001: ("Error register", U8, "ro", "0", 1),
    0x1005: ("COB-ID SYNC", U32, "rw", "0x80", 0),
    0x1006: ("Communication cycle period", U32, "rw", "0", 0),
    0x1014: ("COB-ID EMCY", U32, "ro", "$NODEID+0x80", 0),
    0x1017: ("Producer heartbeat time", U16, "rw", "100", 0),
    0x6007: ("Abort connection option code", I16, "rw", "1", 0),
    0x603F: ("Error code", U16, "ro", "0", 1),
    0x6040: ("Controlword", U16, "rw", "0", 1),
    0x6041: ("Statusword", U16, "ro", "0", 1),
    0x605A: ("Quick stop option code", I16, "rw", "2", 0),
    0x6060: ("Modes of operation", I8, "rw", "0", 1),
    0x6061: ("Modes of operation display", I8, "ro", "0", 1),
    0x6064: ("Position actual value", I32, "ro", "0", 1),
    0x606C: ("Velocity actual value", I32, "ro", "0", 1),
    0x6071: ("Target torque", I16, "rw", "0", 1),
    0x6072: ("Max torque", U16, "rw", "1000", 0),
    0x6075: ("Motor rated current", U32, "rw", "2900", 0),
    0x6076: ("Motor rated torque", U32, "rw", "74", 0),
    0x6077: ("Torque actual value", I16, "ro", "0", 1),
    0x6078: ("Current actual value", I16, "ro", "0", 1),
    0x6502: ("Supported drive modes", U32, "ro", "0x00000200", 0),
}
# records/arrays: index: (name, object type, [(sub name, type, access, default)])
MAP = 8  # mapping entries per PDO
RECORDS = {
    0x1016: ("Consumer heartbeat time", 0x8, [("Consumer heartbeat time 1", U32, "rw", "0")]),
    0x1018: ("Identity object", 0x9, [("Vendor-ID", U32, "ro", "0x00000000"), ("Product code", U32, "ro", "0x00000402"),
                                      ("Revision number", U32, "ro", "0x00010000"), ("Serial number", U32, "ro", "0")]),
}
for n, (rx, tx, rmap, tmap) in enumerate((
    ("$NODEID+0x200", "$NODEID+0x180", ["0x60400010", "0x60710010"], ["0x60410010", "0x60640020", "0x60770010"]),
    ("0x80000300", "$NODEID+0x280", [], ["0x606C0020", "0x60780010", "0x60610008"]),
)):
    RECORDS[0x1400 + n] = (f"RPDO{n + 1} communication parameter", 0x9, [
        ("COB-ID", U32, "rw", rx), ("Transmission type", U8, "rw", "1")])
    RECORDS[0x1800 + n] = (f"TPDO{n + 1} communication parameter", 0x9, [
        ("COB-ID", U32, "rw", tx), ("Transmission type", U8, "rw", "1"), ("Inhibit time", U16, "rw", "0"),
        ("Reserved", U8, "rw", "0"), ("Event timer", U16, "rw", "0")])
    RECORDS[0x1600 + n] = (f"RPDO{n + 1} mapping parameter", 0x9, [
        (f"Mapped object {i + 1}", U32, "rw", rmap[i] if i < len(rmap) else "0") for i in range(MAP)])
    RECORDS[0x1A00 + n] = (f"TPDO{n + 1} mapping parameter", 0x9, [
        (f"Mapped object {i + 1}", U32, "rw", tmap[i] if i < len(tmap) else "0") for i in range(MAP)])
COUNTS = {0x1600: 2, 0x1601: 0, 0x1A00: 3, 0x1A01: 3}


def var(lines: list[str], section: str, name: str, dtype: int, access: str, default: str, pdo: int) -> None:
    lines += [f"[{section}]", f"ParameterName={name}", "ObjectType=0x7", f"DataType=0x{dtype:04X}",
              f"AccessType={access}", f"DefaultValue={default}", f"PDOMapping={pdo}", ""]


def main() -> None:
    lines = ["[FileInfo]", "FileName=spray_cia402.eds", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
             "Description=spray-hil virtual CiA 402 servo drive (70 W DC motor, 33:1), CST",
             "CreatedBy=tools/make_cia402_eds.py", "",
             "[DeviceInfo]", "VendorName=spray-hil", "ProductName=spray-hil virtual CiA 402 drive",
             "BaudRate_125=1", "BaudRate_250=1", "BaudRate_500=1", "BaudRate_1000=1", "SimpleBootUpSlave=1",
             "Granularity=8", "NrOfRXPDO=2", "NrOfTXPDO=2", "LSS_Supported=0", "",
             "[Comments]", "Lines=2",
             "Line1=Units: position in encoder counts, velocity in counts/s,",
             "Line2=torque and current in per mille of 0x6076 (mN m) and 0x6075 (mA).", ""]
    for index in sorted({*VARS, *RECORDS}):
        if index in VARS:
            var(lines, f"{index:04X}", *VARS[index])
            continue
        name, otype, subs = RECORDS[index]
        lines += [f"[{index:04X}]", f"ParameterName={name}", f"ObjectType=0x{otype:X}", f"SubNumber={len(subs) + 1}", ""]
        count = str(COUNTS.get(index, len(subs)))
        var(lines, f"{index:04X}sub0", "Number of entries", U8, "rw" if index in COUNTS else "ro", count, 0)
        for i, sub in enumerate(subs, start=1):
            var(lines, f"{index:04X}sub{i:X}", *sub, 0)
    OUT.write_text("\n".join(lines))
    print(OUT)


if __name__ == "__main__":
    main()
