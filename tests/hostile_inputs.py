"""Hand-made hostile files for tests/test_fuzz.py: lying headers, bombs, pickles, deep nesting."""
from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib

import numpy as np


def pose_arrays(n: int = 12) -> dict:
    from generator.skeleton import JOINTS
    rng = np.random.default_rng(0)
    return dict(keypoints=rng.uniform(0, 255, (n, 21, 2)).astype(np.float32),
                confidence=rng.uniform(0, 1, (n, 21)).astype(np.float32), fps=np.float64(30),
                size=np.asarray([256, 256], np.int64), joints=np.asarray(JOINTS), meta=np.asarray("{}"),
                style=np.asarray("popping"))


def npz(arrays: dict, compress: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    return buf.getvalue()


def npy_with_header(shape, dtype: str = "<f4", payload: bytes = b"\0" * 64) -> bytes:
    header = repr({"descr": dtype, "fortran_order": False, "shape": tuple(shape)}).encode()
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + payload


def zip_of(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def hostile_npz_files() -> list[bytes]:
    members = {}
    for name, arr in pose_arrays().items():
        buf = io.BytesIO()
        np.save(buf, arr)
        members[f"{name}.npy"] = buf.getvalue()
    out = []
    for name, shape in [("keypoints", (10**9, 21, 2)), ("keypoints", (2**40, 21, 2)), ("confidence", (10**9, 21)),
                        ("keypoints", (12, 10**8, 2)), ("size", (10**10,)), ("meta", (10**9,))]:
        hostile = dict(members, **{f"{name}.npy": npy_with_header(shape, "<U8" if name == "meta" else "<f4")})
        out.append(zip_of(hostile))
    out.append(zip_of(dict(members, **{"keypoints.npy": npy_with_header((12, 21, 2), "|O")})))   # pickled objects
    out.append(npz(dict(pose_arrays(), meta=np.asarray("[" * 100000))))                          # deep JSON
    out.append(npz(dict(pose_arrays(), meta=np.asarray('{"a": ' + "9" * 5000 + "}"))))
    out.append(npz(dict(pose_arrays(), fps=np.asarray([1.0, 2.0]))))
    out.append(npz(dict(pose_arrays(), fps=np.asarray("fast"))))
    out.append(npz(dict(pose_arrays(), size=np.asarray([2**62, -5]))))
    out.append(npz(dict(pose_arrays(), size=np.asarray([[1, 2], [3, 4]]))))
    out.append(npz(dict(pose_arrays(), keypoints=np.zeros((0, 21, 2), np.float32))))
    out.append(npz(dict(pose_arrays(), keypoints=np.full((12, 21, 2), np.nan, np.float32))))
    out.append(npz(dict(pose_arrays(), keypoints=np.zeros((12, 21, 2), np.complex64))))
    out.append(npz(dict(pose_arrays(), keypoints=np.zeros((12, 21, 2), "U3"))))
    out.append(npz(dict(pose_arrays(), style=np.zeros(3))))
    out.append(npz(dict(pose_arrays(), joints=np.asarray(["a"] * 21))))
    out.append(npy_with_header((10**9, 21, 2)))                                                   # .npy, not .npz
    out.append(b"\x80\x04\x95" + b"\0" * 40)                                                       # a pickle
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:   # 100 MB of zeros in ~100 kB
        with z.open("keypoints.npy", "w", force_zip64=True) as f:
            f.write(npy_with_header((100 * 2**20 // 168, 21, 2), payload=b""))
            zeros = bytes(1 << 20)
            for _ in range(100):
                f.write(zeros)
    out.append(bomb.getvalue())
    return out


def png_claiming(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def safetensors_bytes(header: dict, payload: bytes = b"") -> bytes:
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + payload
