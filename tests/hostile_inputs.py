"""Hand-made hostile files for tests/test_fuzz.py: lying headers, bombs, pickles, deep nesting."""

from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib

import numpy as np


def pose_arrays(n: int = 12) -> dict:
    from generator.contract.skeleton import JOINTS

    rng = np.random.default_rng(0)
    return dict(
        keypoints=rng.uniform(0, 255, (n, 21, 2)).astype(np.float32),
        confidence=rng.uniform(0, 1, (n, 21)).astype(np.float32),
        fps=np.float64(30),
        size=np.asarray([256, 256], np.int64),
        joints=np.asarray(JOINTS),
        meta=np.asarray("{}"),
        style=np.asarray("popping"),
    )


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
    for name, shape in [
        ("keypoints", (10**9, 21, 2)),
        ("keypoints", (2**40, 21, 2)),
        ("confidence", (10**9, 21)),
        ("keypoints", (12, 10**8, 2)),
        ("size", (10**10,)),
        ("meta", (10**9,)),
    ]:
        hostile = dict(members, **{f"{name}.npy": npy_with_header(shape, "<U8" if name == "meta" else "<f4")})
        out.append(zip_of(hostile))
    out.append(zip_of(dict(members, **{"keypoints.npy": npy_with_header((12, 21, 2), "|O")})))  # pickled objects
    out.append(npz(dict(pose_arrays(), meta=np.asarray("[" * 100000))))  # deep JSON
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
    out.append(npy_with_header((10**9, 21, 2)))  # .npy, not .npz
    out.append(b"\x80\x04\x95" + b"\0" * 40)  # a pickle
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:  # 100 MB of zeros in ~100 kB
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


# --- pickles (AIST++ keypoints2d/*.pkl) -------------------------------------------------------


def _short(text: str) -> bytes:
    raw = text.encode()
    return b"\x8c" + bytes([len(raw)]) + raw


def numpy_dtypes_bypass(target: str, payload: bytes = b"import os  # owned\n") -> bytes:
    """The reproduction of issue #17: protocol-4 dotted names reach through an allow-list that
    accepted any ``numpy.dtypes*`` name: ``numpy.dtypes.BytesDType.type.tofile(numpy.bytes_(payload), PATH)``
    writes PATH (a ``.pth`` in site-packages runs at the next Python start)."""
    tofile = _short("numpy") + _short("dtypes.BytesDType.type.tofile") + b"\x93"
    bytes_ = _short("numpy") + _short("dtypes.BytesDType.type") + b"\x93"
    arg = bytes_ + b"C" + bytes([len(payload)]) + payload + b"\x85R"  # numpy.bytes_(payload)
    call = tofile + arg + _short(target) + b"\x86R"  # .tofile(arg, target)
    return b"\x80\x04" + b"}" + _short("keypoints2d") + call + b"s."


def hostile_pickles(target: str) -> list[tuple[str, bytes]]:
    """Pickles that must all be refused; ``target`` is the file a successful attack would write."""
    import pickle

    t = target.encode()
    good = pickle.dumps({"keypoints2d": np.zeros((1, 2, 17, 3), np.float32)}, protocol=2)
    out = [
        ("numpy.dtypes bypass (protocol 4)", numpy_dtypes_bypass(target)),
        ("numpy.dtypes prefix via GLOBAL", b"\x80\x02cnumpy\ndtypes.BytesDType\n)R."),
        ("os.system", b"\x80\x02cos\nsystem\nX\x05\x00\x00\x00touchq\x00\x85R."),
        ("posix.system", b"cposix\nsystem\n(S'touch " + t + b"'\ntR."),
        ("builtins.eval", b"cbuiltins\neval\n(S'1+1'\ntR."),
        (
            "builtins.open via STACK_GLOBAL",
            b"\x80\x04" + _short("builtins") + _short("open") + b"\x93" + _short(target) + _short("w") + b"\x86R.",
        ),
        ("numpy.load", b"\x80\x04" + _short("numpy") + _short("load") + b"\x93" + _short(target) + b"\x85R."),
        ("numpy.ndarray.tofile (dotted)", b"\x80\x04" + _short("numpy") + _short("ndarray.tofile") + b"\x93."),
        ("numpy.core prefix module", b"\x80\x04" + _short("numpy.core.multiarray.os") + _short("system") + b"\x93."),
        (
            "numpy._core.multiarray._reconstruct of a foreign class",
            b"\x80\x02cnumpy._core.multiarray\n_reconstruct\ncos\nsystem\nK\x00\x85C\x01b\x87R.",
        ),
        ("object dtype array", pickle.dumps(np.array([None, 1], dtype=object), protocol=2)),
        ("structured dtype array", pickle.dumps(np.zeros(2, dtype=[("a", "<f4"), ("b", "<i4")]), protocol=2)),
        ("INST opcode", b"(ios\nsystem\nS'x'\n."),
        ("OBJ / NEWOBJ", b"\x80\x02cnumpy\nndarray\n)\x81."),
        ("PERSID", b"Pfoo\n."),
        ("EXT1", b"\x80\x02\x82\x01."),
        ("LONG4 (huge int)", b"\x80\x02\x8b\xff\xff\xff\x7f" + b"\0" * 16 + b"."),
        ("protocol 0 text", b"(dp0\nS'keypoints2d'\np1\nI1\ns."),
        ("deep MARKs", b"\x80\x02" + b"(" * 200_000 + b"."),
        ("deep tuples", b"\x80\x02N" + b"\x85" * 5000 + b"."),
        ("truncated", good[: len(good) // 2]),
        ("empty", b""),
        ("array larger than its data", good.replace(b"K\x01K\x02K\x11K\x03", b"J\x00\xca\x9a;K\x02K\x11K\x03")),
        ("out-of-band buffer", b"\x80\x05\x97."),
    ]
    return out


# --- weights configs that would allocate tens of GB, or crash a constructor ------------------

RENDERER_CONFIG = {
    "generator": {
        "label_channels": 3,
        "output_channels": 3,
        "temporal": True,
        "ngf": 8,
        "n_downsample": 2,
        "n_blocks": 1,
        "max_channels": 32,
        "outer_kernel": 3,
        "upsample": "transpose",
        "padding": "reflect",
        "local_enhancer": False,
        "ngf_local": 8,
        "composite": False,
        "background_size": 64,
        "texture_channels": 0,
        "texture_size": 64,
        "input_rank": 0,
        "fine_skip": False,
    },
    "size": 64,
    "label_mode": "rgb",
}


def renderer_config_bombs() -> list[tuple[str, dict]]:
    def with_gen(**kw):
        return dict(RENDERER_CONFIG, generator=dict(RENDERER_CONFIG["generator"], **kw))

    return [
        ("n_downsample 100000", with_gen(n_downsample=100000)),
        ("ngf 1e7", with_gen(ngf=1e7)),
        ("ngf 10**7", with_gen(ngf=10**7)),
        ("ngf '16'", with_gen(ngf="16")),
        ("ngf true", with_gen(ngf=True)),
        ("padding 'circular'", with_gen(padding="circular")),
        ("wide and deep within each bound", with_gen(ngf=256, max_channels=1024, n_blocks=32, n_downsample=8)),
        ("size 100000", dict(RENDERER_CONFIG, size=100000)),
        ("size 2048 with 64 channels", dict(with_gen(ngf=64), size=2048)),
        ("size nan", dict(RENDERER_CONFIG, size=float("nan"))),
        ("label_mode list", dict(RENDERER_CONFIG, label_mode=["rgb"])),
        ("unknown field 10**12", with_gen(new_width=10**12)),
        ("unknown field nan", with_gen(new_scale=float("nan"))),
        ("generator not a mapping", dict(RENDERER_CONFIG, generator=[1, 2])),
    ]


def generator_config_bombs() -> list[tuple[str, dict]]:
    return [
        ("d_model 10**6", {"d_model": 10**6}),
        ("n_layers 10**5", {"n_layers": 10**5}),
        ("d_ff 1e9", {"d_ff": 1e9}),
        ("window -1", {"window": -1}),
        ("fps inf", {"fps": float("inf")}),
        ("n_heads 0", {"n_heads": 0}),
        ("d_model 66 with 4 heads", {"d_model": 66}),
        ("wide and deep within each bound", {"d_model": 1024, "d_ff": 8192, "n_layers": 32}),
        ("conv_channels 10**4 long", {"conv_channels": [16] * 10**4}),
        ("styles a dict", {"styles": {"a": 1}}),
    ]


# --- .npz bombs whose members are each modest but add up ------------------------------------


def zip_of_repeated_member(names: list[str], data: bytes) -> bytes:
    """A zip whose members all hold ``data``, compressed once (a real multi-member bomb: 40
    members of 63 MB of zeros in ~2.6 MB, as in issue #17)."""
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    packed = comp.compress(data) + comp.flush()
    crc = zlib.crc32(data)
    body, central = io.BytesIO(), io.BytesIO()
    for name in names:
        raw = name.encode()
        offset = body.tell()
        body.write(
            struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(packed), len(data), len(raw), 0)
            + raw
            + packed
        )
        central.write(
            struct.pack(
                "<IHHHHHHIIIHHHHHII",
                0x02014B50,
                20,
                20,
                0,
                8,
                0,
                0x21,
                crc,
                len(packed),
                len(data),
                len(raw),
                0,
                0,
                0,
                0,
                0,
                offset,
            )
            + raw
        )
    cd = central.getvalue()
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(names), len(names), len(cd), body.tell(), 0)
    return body.getvalue() + cd + end


def npz_multi_member_bomb(members: int = 40, member_mb: int = 63) -> bytes:
    rows = (member_mb << 20) // 168
    npy = npy_with_header((rows, 21, 2), payload=bytes(rows * 168))
    names = ["keypoints.npy", "confidence.npy"] + [f"extra{i}.npy" for i in range(members - 2)]
    return zip_of_repeated_member(names, npy)


def npz_many_members(members: int = 5000) -> bytes:
    small = npy_with_header((1,), payload=b"\0" * 4)
    return zip_of_repeated_member([f"a{i}.npy" for i in range(members)], small)
