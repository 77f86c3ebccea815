"""Hostile pickles (issue 24, rows 1-4): bounded depth, sharing, object count and declared array
bytes, checked before anything is hashed or allocated; and valid protocol-2 files that hold an
empty array or ``b''``.

The hostile files are built here, opcode by opcode. Each is read in a child process (with a
timeout and an address-space limit), so a crash or a hang of the reader fails the test instead of
taking pytest down.
"""

from __future__ import annotations

import json
import pickle
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geoworld_cli.data.features import FeatureStore
from geoworld_cli.extraction.config import ExtractConfig
from geoworld_cli.extraction.stage import run_extract
from geoworld_cli.features_import.readers import read_feature_file
from geoworld_cli.features_import.safe_pickle import MAX_DEPTH, UnsafePickle, safe_loads
from geoworld_cli.run import RunDir

REPO = Path(__file__).resolve().parents[1]

READER = """
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
from geoworld_cli.features_import.readers import FeatureFileError, read_feature_file
for p in sys.argv[1:]:
    try:
        got = read_feature_file(p, "auto")
        print(json.dumps({"path": p, "shape": list(got.array.shape)}), flush=True)
    except FeatureFileError as e:
        print(json.dumps({"path": p, "error": str(e)}), flush=True)
"""


def read_isolated(paths: list[Path], timeout: float = 60) -> dict[str, dict]:
    """path name -> {"shape": ...} or {"error": reason}, read by a child process."""
    r = subprocess.run(
        [sys.executable, "-c", READER, *map(str, paths)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert r.returncode == 0, f"reader exited {r.returncode}: {r.stderr[-2000:]}"
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    return {Path(row["path"]).name: row for row in rows}


# --------------------------------------------------------------------- opcode builders
PROTO2 = b"\x80\x02"
EMPTY_DICT, EMPTY_TUPLE, TUPLE1, TUPLE2, SETITEM, STOP, POP = (
    b"}",
    b")",
    b"\x85",
    b"\x86",
    b"s",
    b".",
    b"0",
)


def binint1(n: int) -> bytes:
    return b"K" + bytes([n])


def put(i: int) -> bytes:
    return b"r" + struct.pack("<I", i)  # LONG_BINPUT


def get(i: int) -> bytes:
    return b"j" + struct.pack("<I", i)  # LONG_BINGET


def deep_tuple_key(levels: int) -> bytes:
    """{((((),),),...): 1}, the tuple nested ``levels`` deep (row 1)."""
    return PROTO2 + EMPTY_DICT + EMPTY_TUPLE + TUPLE1 * levels + binint1(1) + SETITEM + STOP


def shared_tuple_key(levels: int) -> bytes:
    """{t: 1} with t_0 = (), t_i = (t_{i-1}, t_{i-1}): a few hundred bytes, 2^levels to hash."""
    body = EMPTY_TUPLE + b"q\x00" + POP  # BINPUT 0
    for i in range(levels):  # BINGET i, BINGET i, TUPLE2, BINPUT i+1, POP
        body += b"h%c" % i * 2 + TUPLE2 + b"q%c" % (i + 1) + POP
    return PROTO2 + EMPTY_DICT + body + b"h%c" % levels + binint1(1) + SETITEM + STOP


class _Reduce:
    """Pickles as ``func(*args)`` (and ``BUILD state`` when given)."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def strided_array(shape: tuple[int, ...]) -> bytes:
    """{"frames_features": np.ndarray(shape, 'f4', 4-byte buffer, 0, zero strides)} (row 3)."""
    arr = _Reduce(np.ndarray, (shape, "f4", b"\0\0\0\0", 0, (0,) * len(shape)))
    return pickle.dumps({"frames_features": arr}, protocol=4)


def test_the_hostile_files_are_what_they_claim():
    """The builders make what the rows describe (np.load itself would crash or hang on them)."""
    assert len(shared_tuple_key(60)) < 500
    t = pickle.loads(shared_tuple_key(3))
    assert list(t) == [((((), ()), ((), ())), (((), ()), ((), ())))]
    assert list(pickle.loads(deep_tuple_key(3))) == [((((),),),)]
    z = pickle.loads(strided_array((3, 2)))["frames_features"]
    assert z.shape == (3, 2) and z.strides == (0, 0)


def test_hostile_pickles_are_refused_in_bounded_time_and_memory(tmp_path):
    files = {
        "deep.npy": deep_tuple_key(300_000),  # segfaulted (C stack) when the key was hashed
        "shared.npy": shared_tuple_key(60),  # hung at 100 % CPU hashing 2^60 tuples
        "huge.npy": strided_array((10**6, 10**6)),  # MemoryError outside the reader
        "wide.npy": strided_array((500_000, 512)),  # imported 1 GB of zeros from 4 bytes
        # an object array whose state lists 2 of its 10 elements: numpy reads past the list
        "short_obj.npy": pickle.dumps(
            {
                "frames_features": _Reduce(
                    np._core.multiarray._reconstruct,
                    (np.ndarray, (0,), b"b"),
                    (1, (10,), np.dtype("O"), False, [1, 2]),
                )
            },
            protocol=2,
        ),
        # a memo index of 2^30: the C unpickler would size its memo to 2^31 slots
        "memo.npy": PROTO2 + b"N" + put(2**30) + STOP,
    }
    for name, blob in files.items():
        (tmp_path / name).write_bytes(blob)
    got = read_isolated([tmp_path / n for n in files], timeout=60)
    reasons = {n: got[n].get("error", "") for n in files}
    assert f"nested more than {MAX_DEPTH} levels" in reasons["deep.npy"]
    assert "a tuple of more than 100,000 items" in reasons["shared.npy"]
    assert "declares 4,000,000,000,000 bytes, more than the file holds" in reasons["huge.npy"]
    assert "(500000, 512) float32 declares 1,024,000,000 bytes" in reasons["wide.npy"]
    assert "object array of 10 elements" in reasons["short_obj.npy"]
    assert "memo index 1073741824" in reasons["memo.npy"]
    for name, reason in reasons.items():
        assert reason.startswith(str(tmp_path / name) + ": ") and "\n" not in reason, reason


def test_a_deep_key_is_a_failure_row_and_the_rest_goes_on(tmp_path):
    from test_features_import import TASK, make_crosstask, rows_of, write_s3d_pickle

    data_root = make_crosstask(tmp_path / "ds")
    feats = tmp_path / "feats"
    feats.mkdir()
    for vid in ("v_a1", "vc", "vd", "ve"):
        write_s3d_pickle(feats / f"{TASK}_{vid}.npy", rows_of(vid))
    (feats / f"{TASK}_vb.npy").write_bytes(deep_tuple_key(300_000))
    (feats / f"{TASK}_vc.npy").write_bytes(strided_array((10**6, 10**6)))
    cfg = ExtractConfig(
        dataset="crosstask",
        data_root=data_root,
        split="none",
        encoder="precomputed",
        features_dir=feats,
        part_videos=2,
    )
    cfg.validate()
    res = run_extract(RunDir(tmp_path / "run"), cfg)
    fails = FeatureStore.open(tmp_path / "run" / "extract").failed_videos
    assert set(fails) == {"vb", "vc"} and res.videos_ok == 2  # vd: PDPP drops it
    assert "nested more than" in fails["vb"] and "more than the file holds" in fails["vc"]


def test_each_bound_refuses_in_process():
    with pytest.raises(UnsafePickle, match="nested more than"):
        safe_loads(deep_tuple_key(MAX_DEPTH - 1))  # the dict holding it: MAX_DEPTH + 1 levels
    assert list(safe_loads(deep_tuple_key(MAX_DEPTH - 2)))  # MAX_DEPTH levels: read
    with pytest.raises(UnsafePickle, match="tuple of more than"):
        safe_loads(shared_tuple_key(20))
    assert len(safe_loads(shared_tuple_key(10))) == 1
    with pytest.raises(UnsafePickle, match="more than 1,000,000 opcodes"):
        safe_loads(PROTO2 + b"N0" * 500_001 + b"N" + STOP)
    # a list changed after it was put in another container (how cycles are written)
    cyclic = []
    cyclic.append(cyclic)
    with pytest.raises(UnsafePickle, match="changes a container after nesting it"):
        safe_loads(pickle.dumps(cyclic, protocol=2))
    with pytest.raises(UnsafePickle, match="bytes.. with arguments"):
        safe_loads(pickle.dumps(_Reduce(bytes, (10**12,)), protocol=2))


def test_npy_header_declaring_more_than_the_file_is_refused(tmp_path):
    path = tmp_path / "big.npy"
    np.save(path, np.zeros((2, 4), np.float32))
    blob = path.read_bytes().replace(b"(2, 4)", b"(9999999, 99999)", 1)
    path.write_bytes(blob)
    got = read_isolated([path])["big.npy"]
    assert "header declares (9999999, 99999) float32" in got["error"]


# ------------------------------------------------------------- valid protocol-2 files (row 4)
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_empty_arrays_and_empty_bytes_read_as_np_load(tmp_path, protocol):
    arr = np.arange(3 * 512, dtype=np.float32).reshape(3, 512)
    payload = {
        "frames_features": arr,
        "empty": np.zeros((0, 512), np.float32),
        "tag": b"",
        "name": b"abc",
        "ids": np.array([], np.int64),
    }
    path = tmp_path / "100_v.npy"
    path.write_bytes(pickle.dumps(payload, protocol=protocol))
    want = np.load(path, allow_pickle=True)
    got = safe_loads(path.read_bytes())
    assert set(got) == set(want) and got["tag"] == b"" and got["name"] == b"abc"
    for key in ("frames_features", "empty", "ids"):
        assert type(got[key]) is np.ndarray
        assert got[key].dtype == want[key].dtype and got[key].shape == want[key].shape
        np.testing.assert_array_equal(got[key], want[key])
    feats = read_feature_file(path, "s3d")
    np.testing.assert_array_equal(feats.array, arr)
    assert safe_loads(pickle.dumps(b"", protocol=protocol)) == b""
    empty = safe_loads(pickle.dumps(np.zeros((0, 512), np.float32), protocol=protocol))
    assert type(empty) is np.ndarray and empty.shape == (0, 512)


def test_npy_holding_a_pickled_dict_gives_plain_arrays(tmp_path):
    arr = np.ones((4, 512), np.float32)
    np.save(tmp_path / "x.npy", np.array({"frames_features": arr}, dtype=object))
    got = read_feature_file(tmp_path / "x.npy", "s3d")
    assert got.source == "s3d:npy-pickle"
    np.testing.assert_array_equal(got.array, arr)


def python2_pickle(arr: np.ndarray) -> bytes:
    """``{"frames_features": arr}`` as Python 2's cPickle protocol 0 writes it: array bytes in a
    ``STRING`` opcode with ``\\x`` escapes (non-ASCII), names under ``numpy.core``."""
    raw = repr(arr.astype("<f4").tobytes())[1:]  # b'...' -> '...' (Python 2's str repr)
    rows, cols = arr.shape
    text = (
        "(dp0\nS'frames_features'\np1\ncnumpy.core.multiarray\n_reconstruct\np2\n"
        "(cnumpy\nndarray\np3\n(I0\ntp4\nS'b'\np5\ntp6\nRp7\n"
        f"(I1\n(I{rows}\nI{cols}\ntp8\ncnumpy\ndtype\np9\n(S'f4'\np10\nI0\nI1\ntp11\nRp12\n"
        "(I3\nS'<'\np13\nNNNI-1\nI-1\nI0\ntp14\nbI00\n"
        f"S{raw}\np15\ntp16\nbs."
    )
    return text.encode("ascii")


def test_python2_protocol0_pickles_are_read(tmp_path):
    arr = (np.arange(2 * 512, dtype=np.float32).reshape(2, 512) - 300.5) * 1.7
    blob = python2_pickle(arr)
    assert b"\\x" in blob  # non-ASCII bytes, escaped
    want = pickle.loads(blob, encoding="latin1")["frames_features"]
    np.testing.assert_array_equal(want, arr)
    np.testing.assert_array_equal(safe_loads(blob)["frames_features"], arr)
    (tmp_path / "100_v.npy").write_bytes(blob)
    got = read_feature_file(tmp_path / "100_v.npy", "s3d")
    assert got.source == "s3d:pickle"
    np.testing.assert_array_equal(got.array, arr)
