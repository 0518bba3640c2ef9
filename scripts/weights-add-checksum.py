#!/usr/bin/env python3
"""Re-encodes escape weights or checkpoints of format 1 (no checksum) as format 2.

Format 2 is format 1 with the version field set to 2 and the CRC32C (Castagnoli, u32
little-endian) of every byte before it appended (policy/src/weights.rs). escape refuses
format 1, which has no checksum, so a corrupted file could load without anyone noticing;
this script upgrades such a file in place (or to --out). It needs only Python.

    python3 scripts/weights-add-checksum.py checkpoints/ours-80k/actor.weights
"""
import argparse
import struct
import sys

MAGICS = {b"ESCW": "weights", b"ESCK": "SAC checkpoint", b"ESCP": "PPO checkpoint"}


def crc32c(data: bytes) -> int:
    table = crc32c.table
    crc = 0xFFFFFFFF
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _table():
    t = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        t.append(c)
    return t


crc32c.table = _table()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file")
    p.add_argument("--out", help="write here instead of in place")
    a = p.parse_args()
    data = open(a.file, "rb").read()
    if len(data) < 16 or data[:4] not in MAGICS:
        print(f"{a.file}: not escape weights or a checkpoint (magic {data[:4]!r})", file=sys.stderr)
        return 2
    (version,) = struct.unpack_from("<I", data, 4)
    if version == 2:
        print(f"{a.file}: already format 2 (checksummed); nothing to do")
        return 0
    if version != 1:
        print(f"{a.file}: format {version} is not one this script knows", file=sys.stderr)
        return 2
    body = data[:4] + struct.pack("<I", 2) + data[8:]
    out = body + struct.pack("<I", crc32c(body))
    with open(a.out or a.file, "wb") as f:
        f.write(out)
    print(f"{a.out or a.file}: {MAGICS[data[:4]]} re-encoded as format 2 ({len(out)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
