"""Generated hostile feature files for ``geoworld extract --encoder precomputed``, every format.

Families (each generated, not listed one by one): pickles — a grid of nesting depths (tuples,
lists, dicts; as dict keys and as values), shared sub-tuples and frozensets, recursion,
declared shapes and strides over small buffers, every NumPy dtype kind, truncations at many
offsets, non-array payloads, forbidden globals and opcodes; ``.npy`` / ``.npz`` headers and
declared sizes (a zip bomb too); ``.safetensors`` headers; Parquet tables with every column
given every wrong type and nulls.

Every case is one extract of a two-video CrossTask dataset (one good file, one hostile file),
run in a child process capped at 2 GB of address space with a per-case timeout
(``isolated.py``). Each must be exit 0 with a one-line failure row for the hostile video (or
the video imported, equal to what the reader gives for the file), or exit 2 with one line;
never a traceback, a crash or a hang, and nothing outside the run is written or changed.
"""

from __future__ import annotations

import io
import json
import pickle
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from faultlib import COUNTS, Probe
from isolated import changed, count_crash, run_isolated, snapshot

pytestmark = pytest.mark.faults

TASK = "100"
GOOD, BAD = "good", "bad"
SECONDS = 12


# ------------------------------------------------------------------------------- dataset
def make_dataset(root: Path) -> Path:
    (root / "annotations").mkdir(parents=True)
    (root / "tasks_primary.txt").write_text(f"{TASK}\nToy\nhttp://x\n3\ncut,glue,paint\n\n")
    rows = []
    for vid in (GOOD, BAD):
        rows.append(f"{TASK},{vid},http://x")
        (root / "annotations" / f"{TASK}_{vid}.csv").write_text(
            "1,0.2,3.5\n2,4.1,8.9\n3,9.0,11.2\n"
        )
    (root / "videos.csv").write_text("\n".join(rows) + "\n")
    return root


def good_array(dim: int) -> np.ndarray:
    return np.random.default_rng(dim).standard_normal((SECONDS, dim)).astype(np.float32)


def write_good(folder: Path, fmt: str) -> None:
    """The good video's file, valid for ``fmt``."""
    if fmt == "crosstask":
        np.save(folder / f"{GOOD}.npy", good_array(3200))
    elif fmt == "s3d":
        blob = pickle.dumps({"frames_features": good_array(512)}, protocol=2)
        (folder / f"{TASK}_{GOOD}.npy").write_bytes(blob)
    else:
        np.save(folder / f"{GOOD}.npy", good_array(512))


# ------------------------------------------------------------------- pickle generators
PROTO2 = b"\x80\x02"
EMPTY_DICT, EMPTY_TUPLE, EMPTY_LIST = b"}", b")", b"]"
TUPLE1, TUPLE2, SETITEM, APPEND, STOP, POP, MARK = b"\x85", b"\x86", b"s", b"a", b".", b"0", b"("


def binint1(n: int) -> bytes:
    return b"K" + bytes([n])


def short_str(s: str) -> bytes:
    raw = s.encode()
    return b"\x8c" + bytes([len(raw)]) + raw  # SHORT_BINUNICODE


def features_dict(value: bytes) -> bytes:
    """{"frames_features": <value opcodes>} as protocol 2."""
    return PROTO2 + EMPTY_DICT + short_str("frames_features") + value + SETITEM + STOP


def deep_tuple(levels: int) -> bytes:
    return EMPTY_TUPLE + TUPLE1 * levels


def _nest_lists(levels: int) -> bytes:
    # MARK, then ``levels`` nested: ( ( ( ] l l l  — LIST builds a list of the items above MARK
    return MARK * levels + EMPTY_LIST + b"l" * levels


def deep_dict_value(levels: int) -> bytes:
    """{"k": {"k": ... {}}} nested ``levels`` deep."""
    return (EMPTY_DICT + short_str("k")) * levels + EMPTY_DICT + SETITEM * levels


def shared_tuple(levels: int, frozen: bool = False) -> bytes:
    """t_0 = (), t_i = (t_{i-1}, t_{i-1}) through the memo: 2^levels items to hash."""
    body = EMPTY_TUPLE + b"q\x00" + POP
    for i in range(levels):
        pair = b"h%c" % i * 2
        body += MARK + pair + b"\x91" if frozen else pair + TUPLE2  # FROZENSET
        body += b"q%c" % (i + 1) + POP
    return body + b"h%c" % levels


def as_key(key: bytes) -> bytes:
    """{<key>: 1} (the key is hashed when the dict is built)."""
    return PROTO2 + EMPTY_DICT + key + binint1(1) + SETITEM + STOP


class Reduce:
    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


class Global:
    """Pickles as a reference to the global ``module.name`` called with ``args``."""

    def __init__(self, module: str, name: str, args=()):
        self.module, self.name, self.args = module, name, args

    def blob(self, protocol: int) -> bytes:
        if protocol == 0:
            call = b"c%s\n%s\n(" % (self.module.encode(), self.name.encode())
            call += b"".join(b"V%s\n" % str(a).encode() for a in self.args) + b"tR"
            return b"(dVframes_features\n" + call + b"s."
        ref = short_str(self.module) + short_str(self.name) + b"\x93"  # STACK_GLOBAL
        args = b"".join(short_str(str(a)) for a in self.args)
        call = ref + MARK + args + b"t" + b"R"
        return b"\x80\x04" + EMPTY_DICT + short_str("frames_features") + call + SETITEM + STOP


def ndarray(shape, dtype="f4", buf=b"\0\0\0\0", offset=0, strides=None) -> Reduce:
    return Reduce(np.ndarray, (shape, dtype, buf, offset, strides))


def pickle_cases() -> dict[str, tuple[bytes, np.ndarray | None]]:
    """name -> (file bytes, the array it should import as, or None: a failure row)."""
    cases: dict[str, tuple[bytes, np.ndarray | None]] = {}
    # nesting depth grid: tuples as keys, lists and dicts as the feature value
    for depth in (1, 50, 98, 99, 100, 101, 150, 1_000, 20_000, 300_000):
        cases[f"depth-key-tuple-{depth}"] = (as_key(deep_tuple(depth)), None)
        cases[f"depth-value-list-{depth}"] = (features_dict(_nest_lists(depth)), None)
        cases[f"depth-value-dict-{depth}"] = (features_dict(deep_dict_value(depth)), None)
    # sharing: 2^levels hash work in a few hundred bytes
    for levels in (8, 16, 17, 20, 30, 60, 120):
        cases[f"shared-tuple-{levels}"] = (as_key(shared_tuple(levels)), None)
        cases[f"shared-frozenset-{levels}"] = (as_key(shared_tuple(levels, frozen=True)), None)
        shared_value = features_dict(shared_tuple(levels))
        cases[f"shared-value-{levels}"] = (shared_value, None)
    # recursion: containers that hold themselves
    cyc_list: list = []
    cyc_list.append(cyc_list)
    cyc_dict: dict = {}
    cyc_dict["frames_features"] = cyc_dict
    cyc_tuple_list: list = []
    cyc_tuple_list.append((cyc_tuple_list,))
    for name, obj in {"list": cyc_list, "dict": cyc_dict, "tuple-list": cyc_tuple_list}.items():
        for proto in (0, 2, 4):
            cases[f"recursive-{name}-p{proto}"] = (pickle.dumps(obj, protocol=proto), None)
    # declared shapes and strides over a small buffer
    for shape in [(10**6, 10**6), (500_000, 512), (2**31, 2), (2**62, 2**62), (SECONDS, 512)]:
        for strides in [(0, 0), (-4, 4), (4, -4), (2**40, 4), (3, 1)]:
            blob = pickle.dumps({"frames_features": ndarray(shape, strides=strides)}, 4)
            cases[f"strided-{shape[0]}x{shape[1]}-{strides[0]}_{strides[1]}"] = (blob, None)
    for shape in [(-1, 512), (0, 512), (SECONDS, 0), (SECONDS,), (2, 3, 4)]:
        blob = pickle.dumps({"frames_features": ndarray(shape, strides=None)}, 4)
        cases[f"shape-{'x'.join(map(str, shape))}"] = (blob, None)
    # every dtype kind, as a real array of the right shape
    base = good_array(512)
    for dtype in ["f2", "f8", "i1", "i8", "u2", "?", "c8", "U4", "S4", "V8", "M8[s]", "m8[s]", "O"]:
        arr = base.astype(dtype) if dtype not in ("U4", "S4", "V8", "O") else None
        if arr is None:
            arr = np.zeros((SECONDS, 512), dtype=dtype if dtype != "O" else object)
        want = None
        if np.dtype(dtype).kind in "fiu":
            want = np.ascontiguousarray(arr, dtype=np.float32)
        blob = pickle.dumps({"frames_features": arr}, protocol=2)
        cases[f"dtype-{dtype.replace('[', '_').replace(']', '')}"] = (blob, want)
    structured = np.zeros((SECONDS, 4), dtype=[("a", "f4"), ("b", "i4")])
    cases["dtype-structured"] = (pickle.dumps({"frames_features": structured}, 2), None)
    # truncated at many offsets
    full = pickle.dumps({"frames_features": good_array(512), "steps": [1, 2]}, protocol=2)
    for frac in (0.0, 0.01, 0.1, 0.5, 0.9, 0.999):
        cut = max(1, int(len(full) * frac))
        cases[f"truncated-{frac}"] = (full[:cut], None)
    cases["truncated-no-stop"] = (full[:-1], None)
    # non-array payloads
    payloads = {
        "none": None, "int": 5, "float": float("nan"), "str": "x" * 100, "bytes": b"\0" * 64,
        "list": [[1.0] * 4] * 3, "empty-list": [], "dict": {"a": 1}, "set": {1, 2},
        "0d": np.float32(1.0), "1d": np.ones(4, np.float32), "3d": np.ones((2, 3, 4), "f4"),
        "nan": np.full((SECONDS, 512), np.nan, np.float32), "bool": True,
        "complex": 1j, "big-int": 10**400, "long-str-key": {"x" * 10_000: 1},
    }  # fmt: skip
    for name, value in payloads.items():
        cases[f"payload-{name}"] = (pickle.dumps({"frames_features": value}, protocol=2), None)
    cases["payload-top-list"] = (pickle.dumps([good_array(512)], protocol=2), None)
    cases["payload-top-int"] = (pickle.dumps(7, protocol=2), None)
    cases["payload-dict-no-key"] = (pickle.dumps({"a": 1, "b": 2}, protocol=2), None)
    long_keys = {f"k{i}" * 20_000: i for i in range(10)}
    cases["payload-dict-long-keys"] = (pickle.dumps(long_keys, protocol=2), None)
    cases["payload-dict-newline-keys"] = (pickle.dumps({"a\nb": 1, "c\rd": 2}, 2), None)
    # forbidden globals, by GLOBAL (protocol 0) and STACK_GLOBAL (protocol 4)
    forbidden = [
        ("os", "system", ("true",)), ("builtins", "eval", ("1",)), ("builtins", "exec", ("1",)),
        ("subprocess", "Popen", ("true",)), ("builtins", "getattr", ()), ("numpy", "load", ("/x",)),
        ("numpy", "fromfile", ("/dev/zero",)), ("posix", "system", ("true",)),
        ("builtins", "open", ("/etc/passwd",)), ("collections", "OrderedDict", ()),
        ("numpy.core.multiarray", "scalar", ()), ("builtins", "__import__", ("os",)),
        ("numpy", "frombuffer", ("x",)), ("numpy.ctypeslib", "load_library", ("x", ".")),
        ("torch", "load", ("/x",)), ("builtins", "bytearray", ("9" * 12,)),
    ]  # fmt: skip
    for module, name, args in forbidden:
        for proto in (0, 4):
            blob = Global(module, name, args).blob(proto)
            cases[f"global-{module}.{name}-p{proto}"] = (blob, None)
    # opcodes the reader refuses: persistent ids, extensions, out-of-band buffers, huge memo
    cases["opcode-persid"] = (PROTO2 + b"Pfoo\n" + STOP, None)
    cases["opcode-binpersid"] = (PROTO2 + short_str("x") + b"Q" + STOP, None)
    cases["opcode-ext1"] = (PROTO2 + b"\x82\x01" + STOP, None)
    cases["opcode-next-buffer"] = (b"\x80\x05\x97" + STOP, None)
    cases["opcode-memo-huge"] = (PROTO2 + b"N" + b"r" + struct.pack("<I", 2**31) + STOP, None)
    cases["opcode-get-missing"] = (PROTO2 + b"j" + struct.pack("<I", 7) + STOP, None)
    cases["opcode-many"] = (PROTO2 + b"N0" * 600_000 + b"N" + STOP, None)
    cases["opcode-unknown"] = (PROTO2 + b"\xff" + STOP, None)
    cases["opcode-empty-stack"] = (PROTO2 + SETITEM + STOP, None)
    cases["opcode-binbytes-huge"] = (PROTO2 + b"B" + struct.pack("<I", 2**31) + STOP, None)
    cases["opcode-frame-huge"] = (b"\x80\x04\x95" + struct.pack("<Q", 2**62) + STOP, None)
    cases["bytes-call-huge"] = (pickle.dumps(Reduce(bytes, (10**12,)), protocol=2), None)
    return cases


# --------------------------------------------------------------------- .npy / .npz generators
def npy_header(header: str | bytes, version: tuple[int, int] = (1, 0), pad: bool = True) -> bytes:
    h = header.encode("latin1") if isinstance(header, str) else header
    if pad:
        h = h + b" " * ((64 - (10 + len(h) + 1) % 64) % 64) + b"\n"
    if version[0] == 1:
        return b"\x93NUMPY" + bytes(version) + struct.pack("<H", len(h)) + h
    return b"\x93NUMPY" + bytes(version) + struct.pack("<I", len(h)) + h


def npy_cases() -> dict[str, tuple[bytes, np.ndarray | None]]:
    good = good_array(512)
    data = good.tobytes()
    ok_header = "{'descr': '<f4', 'fortran_order': False, 'shape': (12, 512), }"
    cases: dict[str, tuple[bytes, np.ndarray | None]] = {
        "npy-valid": (npy_header(ok_header) + data, good),
        "npy-v2-valid": (npy_header(ok_header, (2, 0)) + data, good),
        "npy-v3-valid": (npy_header(ok_header, (3, 0)) + data, good),
        "npy-version-9": (npy_header(ok_header, (9, 9)) + data, None),
        "npy-magic-only": (b"\x93NUMPY", None),
        "npy-no-header-len": (b"\x93NUMPY\x01\x00", None),
        "npy-header-len-past-end": (b"\x93NUMPY\x01\x00\xff\xff{'descr'", None),
        "npy-v2-header-len-4g": (b"\x93NUMPY\x02\x00\xff\xff\xff\xff{", None),
        "npy-header-not-dict": (npy_header("[1, 2, 3]") + data, None),
        "npy-header-not-literal": (npy_header("__import__('os')") + data, None),
        "npy-header-deep": (npy_header("(" * 5000 + ")" * 5000) + data, None),
        "npy-header-no-newline": (npy_header(ok_header, pad=False) + data, None),
        "npy-header-not-latin1": (npy_header("{'descr': '\u20ac'}".encode()) + data, None),
    }
    for key, value in {
        "descr": ["'<x9'", "'<f4,<f4'", "5", "None", "'|O'", "[('a', '<f4')]", "'<U4'",
                  "'<f4' * 10000", "'>f4'", "'<c8'", "'|b1'", "'<M8[s]'"],
        "shape": ["(-1, 512)", "(12, -512)", "(10**6, 10**6)", "(2**62, 2**62)", "(12,)",
                  "()", "(12, 512, 1)", "(12.5, 512)", "'x'", "None", "(0, 512)",
                  "(99999999999999999999, 1)", "(True, 512)"],
        "fortran_order": ["True", "1", "'no'", "None"],
    }.items():  # fmt: skip
        for i, v in enumerate(value):
            fields = {"descr": "'<f4'", "fortran_order": "False", "shape": "(12, 512)"}
            fields[key] = v
            header = "{" + ", ".join(f"'{k}': {x}" for k, x in fields.items()) + ", }"
            want = None
            if key == "fortran_order" and v == "True":
                want = np.frombuffer(data, "<f4").reshape(12, 512, order="F").astype(np.float32)
            cases[f"npy-{key}-{i}"] = (npy_header(header) + data, want)
    for name, header in {
        "missing-shape": "{'descr': '<f4', 'fortran_order': False, }",
        "missing-descr": "{'fortran_order': False, 'shape': (12, 512), }",
        "extra-key": "{'descr': '<f4', 'fortran_order': False, 'shape': (12, 512), 'x': 1, }",
    }.items():
        cases[f"npy-{name}"] = (npy_header(header) + data, None)
    for frac in (0.0, 0.5, 0.99):
        cut = npy_header(ok_header) + data[: int(len(data) * frac)]
        cases[f"npy-data-truncated-{frac}"] = (cut, None)
    cases["npy-data-extra"] = (npy_header(ok_header) + data + b"\0" * 100, None)
    # object arrays in an .npy: the pickle after the header goes through the safe reader
    obj = "{'descr': '|O', 'fortran_order': False, 'shape': (), }"
    cases["npy-object-forbidden"] = (
        npy_header(obj) + Global("os", "system", ("true",)).blob(4),
        None,
    )
    cases["npy-object-deep"] = (npy_header(obj) + as_key(deep_tuple(300_000)), None)
    cases["npy-object-shared"] = (npy_header(obj) + as_key(shared_tuple(60)), None)
    cases["npy-object-garbage"] = (npy_header(obj) + b"\x80\x02garbage", None)

    # .npz archives
    def npz(members: dict[str, bytes], method=zipfile.ZIP_STORED) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", method) as z:
            for n, b in members.items():
                z.writestr(n, b)
        return buf.getvalue()

    good_npy = npy_header(ok_header) + data
    cases["npz-valid"] = (npz({"frames_features.npy": good_npy}), good)
    cases["npz-empty"] = (npz({}), None)
    cases["npz-two-unnamed"] = (npz({"a.npy": good_npy, "b.npy": good_npy}), None)
    cases["npz-member-not-npy"] = (npz({"frames_features.npy": b"hello"}), None)
    cases["npz-member-huge-header"] = (
        npz({"frames_features.npy": npy_header(ok_header.replace("(12, 512)", "(2**40, 512)"))}),
        None,
    )
    cases["npz-member-pickle-forbidden"] = (
        npz({"frames_features.npy": npy_header(obj) + Global("os", "system", ("x",)).blob(4)}),
        None,
    )
    cases["npz-nested-zip"] = (npz({"frames_features.npy": npz({"x.npy": good_npy})}), None)
    cases["npz-truncated"] = (npz({"frames_features.npy": good_npy})[:200], None)
    cases["npz-many-members"] = (npz({f"m{i}.npy": b"" for i in range(5000)}), None)
    damaged = bytearray(npz({"frames_features.npy": good_npy}, zipfile.ZIP_DEFLATED))
    damaged[60:80] = b"\xff" * 20
    cases["npz-bad-crc"] = (bytes(damaged), None)
    cases["npz-zip-bomb"] = (zip_bomb(3 << 30), None)  # 3 GB of zeros in 14 MB
    return cases


def zip_bomb(size: int) -> bytes:
    """An .npz whose member inflates to ``size`` bytes (an .npy header declaring all of it)."""
    header = npy_header(
        f"{{'descr': '<f4', 'fortran_order': False, 'shape': ({size // 2048}, 512), }}"
    )
    comp = zlib.compressobj(1, zlib.DEFLATED, -15)
    chunk = b"\0" * (16 << 20)
    parts = [comp.compress(header)]
    crc = zlib.crc32(header)
    left = size // 2048 * 2048
    while left:
        n = min(left, len(chunk))
        parts.append(comp.compress(chunk[:n]))
        crc = zlib.crc32(chunk[:n], crc)
        left -= n
    parts.append(comp.flush())
    body = b"".join(parts)
    total = len(header) + size // 2048 * 2048
    name = b"frames_features.npy"
    # zip64 is needed past 4 GB; 3 GB fits the 32-bit fields
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, crc, len(body), total,
                        len(name), 0) + name  # fmt: skip
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0, crc, len(body),
                          total, len(name), 0, 0, 0, 0, 0, 0) + name  # fmt: skip
    offset = len(local) + len(body)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), offset, 0)
    return local + body + central + end


# ------------------------------------------------------------------ .safetensors generators
def safetensors_blob(header, data: bytes = b"", length: int | None = None) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    n = len(raw) if length is None else length
    return struct.pack("<Q", n) + raw + data


def safetensors_cases() -> dict[str, tuple[bytes, np.ndarray | None]]:
    good = good_array(512)
    data = good.tobytes()
    tensor = {"dtype": "F32", "shape": [12, 512], "data_offsets": [0, len(data)]}
    cases: dict[str, tuple[bytes, np.ndarray | None]] = {
        "st-valid": (safetensors_blob({"features": tensor}, data), good),
        "st-len-huge": (safetensors_blob({"features": tensor}, data, 2**63), None),
        "st-len-past-end": (safetensors_blob({"features": tensor}, data, 10**6), None),
        "st-len-zero": (safetensors_blob({"features": tensor}, data, 0), None),
        "st-not-json": (safetensors_blob(b"{not json", data), None),
        "st-not-utf8": (safetensors_blob(b'{"\xff": 1}', data), None),
        "st-deep-json": (safetensors_blob(b"{" + b'"a":[' * 100_000 + b"]" * 100_000 + b"}"), None),
        "st-list": (safetensors_blob(b"[1, 2]        ", data), None),
        "st-empty": (safetensors_blob({}, b""), None),
        "st-two-unnamed": (
            safetensors_blob({"a": tensor, "b": {**tensor}}, data),
            None,
        ),
        "st-metadata-only": (safetensors_blob({"__metadata__": {"x": "y"}}), None),
        "st-metadata-bad": (
            safetensors_blob({"__metadata__": {"x": 1}, "features": tensor}, data),
            None,
        ),
        "st-truncated": (safetensors_blob({"features": tensor}, data[:100]), None),
        "st-extra-data": (safetensors_blob({"features": tensor}, data + b"\0" * 16), None),
    }
    for key, values in {
        "dtype": ["F16", "BF16", "F64", "I64", "U8", "BOOL", "F8_E4M3", "X9", 5, None, "C64"],
        "shape": [[12], [12, 512, 1], [], [-12, 512], [10**6, 10**6], [2**62, 2**62], [12.5, 512],
                  "x", [0, 512], [None, 512]],
        "data_offsets": [[0, 10], [0, 10**12], [10, 0], [-1, len(data)], [0], "x",
                         [2**64, 2**64 + 4], [len(data), len(data)]],
    }.items():  # fmt: skip
        for i, v in enumerate(values):
            t = {**tensor, key: v}
            want = None
            if key == "dtype" and v in ("F16", "BF16", "F64", "I64", "U8", "BOOL"):
                want = None  # sizes no longer match the offsets: refused either way
            cases[f"st-{key}-{i}"] = (safetensors_blob({"features": t}, data), want)
    f16 = good.astype(np.float16)
    t16 = {"dtype": "F16", "shape": [12, 512], "data_offsets": [0, f16.nbytes]}
    cases["st-f16-valid"] = (safetensors_blob({"features": t16}, f16.tobytes()), f16.astype("f4"))
    return cases


# ------------------------------------------------------------------------------- the runs
def extract_args(run: Path, data: Path, features: Path, fmt: str) -> list:
    return [
        "extract", "--run", run, "--dataset", "crosstask", "--data-root", data, "--split",
        "none", "--encoder", "precomputed", "--features-dir", features, "--features-format",
        fmt, "--part-videos", "1",
    ]  # fmt: skip


def check_case(probe: Probe, res, label: str, run: Path, want_sha: str | None) -> None:
    """One generated case: a failure row for the hostile video, exit 2 with one line, or the
    video imported as the reader gives it (equal to ``want_sha`` where the case knows)."""
    count_crash(res, label)
    out = res.outcome
    if out.exit_code != 0:
        probe.expect_error(out)
        return
    from faultlib import has_traceback

    if has_traceback(out):
        probe.expect_error(out)  # counts and raises
    from geoworld_cli.data.features import FeatureStore

    store = FeatureStore.open(run / "extract")
    fails = store.failed_videos
    COUNTS.inputs_tried += 1
    must_accept = want_sha is not None and not label.startswith("crosstask/")
    if BAD in fails and not must_accept:
        reason = fails[BAD]
        if "\n" in reason or len(reason) > 2000 or GOOD in fails:
            COUNTS.failures.append(f"unclean failure row: {label}: {reason[:300]!r}")
            raise AssertionError(f"{label}: failure row not one short line: {reason[:300]!r}")
        COUNTS.clean_errors += 1
        return
    imported = {k[0] for k in store.keys}
    read = res.read or {}
    ok = BAD in imported and "sha" in read and (want_sha is None or read["sha"] == want_sha)
    if not ok:
        COUNTS.failures.append(f"wrong result: {label}: {read!r} {fails.get(BAD)!r}")
        raise AssertionError(f"{label}: not the expected result: {read!r} {fails.get(BAD)!r}")
    COUNTS.accepted += 1


def run_family(probe: Probe, tmp: Path, files: dict[str, tuple[bytes, np.ndarray | None]],
               formats: tuple[str, ...], name_of) -> None:  # fmt: skip
    data = make_dataset(tmp / "data")
    cases, meta = [], {}
    for fmt in formats:
        for name, (blob, want) in files.items():
            cid = f"{fmt}/{name}"
            feats = tmp / "feats" / fmt / name
            feats.mkdir(parents=True)
            write_good(feats, fmt)
            path = feats / name_of(fmt)
            path.write_bytes(blob)
            run = tmp / "runs" / fmt / name
            sha = None
            if want is not None:
                import hashlib

                sha = hashlib.sha256(np.ascontiguousarray(want, np.float32).tobytes()).hexdigest()
            cases.append({"id": cid, "args": extract_args(run, data, feats, fmt),
                          "read": str(path), "fmt": fmt})  # fmt: skip
            meta[cid] = (run, sha)
    before = snapshot(tmp, skip=(tmp / "runs",))
    results = run_isolated(cases, cap=2 << 30, per_case=60)
    problems = []
    for cid, (run, sha) in meta.items():
        try:
            check_case(probe, results[cid], cid, run, sha)
        except AssertionError as e:
            problems.append(str(e)[:400])
    after = snapshot(tmp, skip=(tmp / "runs",))
    outside = changed(before, after)
    probe.data_check(not outside, f"files outside the runs changed: {outside[:5]}")
    assert not problems, f"{len(problems)} of {len(meta)} cases: " + "\n".join(problems[:15])


def bad_name(fmt: str) -> str:
    return f"{TASK}_{BAD}.npy" if fmt == "s3d" else f"{BAD}.npy"


def test_generated_pickles(probe, tmp_path):
    run_family(probe, tmp_path, pickle_cases(), ("s3d", "auto"), bad_name)


def test_generated_npy_and_npz(probe, tmp_path):
    run_family(probe, tmp_path, npy_cases(), ("auto", "crosstask", "generic"), bad_name)


def test_generated_safetensors(probe, tmp_path):
    run_family(
        probe, tmp_path, safetensors_cases(), ("generic", "auto"), lambda f: f"{BAD}.safetensors"
    )


# ------------------------------------------------------------------ Parquet table generators
def parquet_cases() -> dict[str, object]:
    """name -> a pyarrow Table (or raw bytes) for ``--features-dir TABLE.parquet``."""
    import pyarrow as pa

    dim = 8
    rows = [(v, s, good_array(dim)[s].tolist()) for v in (GOOD, BAD) for s in range(SECONDS)]
    n = len(rows)
    bad_rows = [i for i, r in enumerate(rows) if r[0] == BAD]
    columns = {
        "video_id": pa.array([r[0] for r in rows]),
        "second": pa.array([r[1] for r in rows], pa.int64()),
        "feature": pa.array([r[2] for r in rows], pa.list_(pa.float32())),
    }
    wrong = {
        "string": lambda: pa.array(["x"] * n),
        "int": lambda: pa.array(list(range(n)), pa.int64()),
        "uint8": lambda: pa.array([i % 200 for i in range(n)], pa.uint8()),
        "float": lambda: pa.array([0.5] * n),
        "nan": lambda: pa.array([float("nan")] * n),
        "bool": lambda: pa.array([True] * n),
        "binary": lambda: pa.array([b"\xff\x00"] * n),
        "null-type": lambda: pa.nulls(n),
        "timestamp": lambda: pa.array([0] * n, pa.timestamp("s")),
        "date": lambda: pa.array([0] * n, pa.date32()),
        "decimal": lambda: pa.array([0] * n, pa.decimal128(5, 2)),
        "struct": lambda: pa.array([{"a": 1}] * n),
        "map": lambda: pa.array([[("a", 1)]] * n, pa.map_(pa.string(), pa.int64())),
        "list-string": lambda: pa.array([["a"] * dim] * n),
        "list-list": lambda: pa.array([[[1.0]] * dim] * n),
        "list-bool": lambda: pa.array([[True] * dim] * n),
        "list-int": lambda: pa.array([list(range(dim))] * n, pa.list_(pa.int64())),
        "large-list": lambda: pa.array([[1.0] * dim] * n, pa.large_list(pa.float64())),
        "fixed-list": lambda: pa.array([[1.0] * dim] * n, pa.list_(pa.float32(), dim)),
        "dict-string": lambda: pa.array([GOOD, BAD] * (n // 2)).dictionary_encode(),
        "dict-int": lambda: pa.array(list(range(n)), pa.int64()).dictionary_encode(),
        "all-null": None,  # the right type, every value null
    }  # fmt: skip
    cases: dict[str, object] = {}
    for column in columns:
        for name, make in wrong.items():
            data = dict(columns)
            data[column] = pa.nulls(n, columns[column].type) if make is None else make()
            cases[f"{column}-{name}"] = pa.table(data)
        # nulls in the bad video's rows only (one row, every row)
        for which, idx in (("one", bad_rows[:1]), ("all", bad_rows)):
            values = columns[column].to_pylist()
            for i in idx:
                values[i] = None
            data = dict(columns)
            data[column] = pa.array(values, columns[column].type)
            cases[f"{column}-null-{which}"] = pa.table(data)
        data = {k: v for k, v in columns.items() if k != column}
        cases[f"{column}-missing"] = pa.table(data)
    feats = columns["feature"].to_pylist()
    for name, change in {
        "value-nan": lambda f: f[:-1] + [float("nan")],
        "value-inf": lambda f: [float("inf")] + f[1:],
        "value-null": lambda f: [None] + f[1:],
        "short-list": lambda f: f[:-1],
        "empty-list": lambda f: [],
        "long-list": lambda f: f * 1000,
    }.items():
        values = list(feats)
        values[bad_rows[3]] = change(values[bad_rows[3]])
        cases[f"feature-{name}"] = pa.table(
            {**columns, "feature": pa.array(values, columns["feature"].type)}
        )
    secs = columns["second"].to_pylist()
    for name, change in {
        "negative": -1, "huge": 2**62, "repeated": 0, "gap": SECONDS + 5, "min-int": -(2**63),
    }.items():  # fmt: skip
        values = list(secs)
        values[bad_rows[2]] = change
        cases[f"second-{name}"] = pa.table({**columns, "second": pa.array(values, pa.int64())})
    fractional = pa.array([float(s) + (0.5 if i in bad_rows else 0.0) for i, s in enumerate(secs)])
    cases["second-fractional"] = pa.table({**columns, "second": fractional})
    for name, vid in {
        "dotdot": "../bad",
        "newline": "bad\nx",
        "slash": "a/bad",
        "empty": "",
    }.items():
        values = [vid if r[0] == BAD else r[0] for r in rows]
        cases[f"video_id-{name}"] = pa.table({**columns, "video_id": pa.array(values)})
    cases["extra-column"] = pa.table({**columns, "extra": pa.array([b"x"] * n)})
    cases["zero-rows"] = pa.table({k: v.slice(0, 0) for k, v in columns.items()})
    cases["only-bad"] = pa.table({k: v.take(bad_rows) for k, v in columns.items()})
    cases["garbage"] = b"PAR1" + b"\xff" * 100 + b"PAR1"
    cases["empty-file"] = b""
    cases["not-parquet"] = b"hello, world\n"
    return cases


def test_generated_parquet_tables(probe, tmp_path):
    import pyarrow.parquet as pq

    data = make_dataset(tmp_path / "data")
    cases, runs = [], {}
    for name, table in parquet_cases().items():
        path = tmp_path / "tables" / name / "features.parquet"
        path.parent.mkdir(parents=True)
        if isinstance(table, bytes):
            path.write_bytes(table)
        else:
            pq.write_table(table, path)
        run = tmp_path / "runs" / name
        cases.append({"id": name, "args": extract_args(run, data, path, "auto")})
        runs[name] = run
    before = snapshot(tmp_path, skip=(tmp_path / "runs",))
    results = run_isolated(cases, cap=2 << 30, per_case=60)
    problems = []
    from faultlib import has_traceback

    from geoworld_cli.data.features import FeatureStore

    for name, run in runs.items():
        try:
            res = results[name]
            count_crash(res, name)
            out = res.outcome
            if out.exit_code != 0 or has_traceback(out):
                probe.expect_error(out, codes=(1, 2) if name == "only-bad" else (2,))
                continue
            store = FeatureStore.open(run / "extract")
            reasons = list(store.failed_videos.values())
            ok = all("\n" not in r and len(r) < 2000 for r in reasons)
            ok = ok and (name == "only-bad" or GOOD in {k[0] for k in store.keys})
            COUNTS.inputs_tried += 1
            if not ok:
                COUNTS.failures.append(f"wrong result: parquet {name}: {reasons[:2]!r}")
                raise AssertionError(f"parquet {name}: {reasons[:2]!r}")
            if BAD in store.failed_videos:
                COUNTS.clean_errors += 1
            else:
                COUNTS.accepted += 1
        except AssertionError as e:
            problems.append(str(e)[:400])
    outside = changed(before, snapshot(tmp_path, skip=(tmp_path / "runs",)))
    probe.data_check(not outside, f"files outside the runs changed: {outside[:5]}")
    assert not problems, f"{len(problems)} of {len(runs)} cases: " + "\n".join(problems[:15])
