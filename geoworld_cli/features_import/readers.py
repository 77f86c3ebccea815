"""Reading one video's precomputed per-second features, whatever the file is.

Formats (``--features-format``):

``crosstask``
    The CrossTask release's ``crosstask_features.zip``: ``<video_id>.npy``, a plain float32 array
    (seconds, 3200) (I3D 1024 + ResNet-152 2048 + audio 128), one vector per second.
``s3d``
    PDPP's ``CrossTask_s3d.zip`` (``processed_data/<task>_<video_id>.npy``) and ``COIN_s3d.zip``
    (``full_npy/<class>_<recipe_type>_<video_id>.npy``): a dict whose ``frames_features`` is the
    (seconds, 512) S3D HowTo100M array. The files are named ``.npy`` but are pickled dicts (or
    ``.npz`` archives, or ``.npy`` files holding a pickled dict); PDPP reads them with
    ``np.load(path, allow_pickle=True)['frames_features']``. Here the container is recognised by
    its first bytes and any pickle goes through ``safe_pickle.RestrictedUnpickler``.
``generic``
    Features computed elsewhere: ``<video_id>.npy`` / ``.npz`` / ``.safetensors`` holding one
    (seconds, D) array (``.npz`` / ``.safetensors``: the only array, or the one named
    ``features`` or ``frames_features``), or one Parquet table (``tables.py``).
``auto``
    Any of the above, file by file, by content (the dimension is then only checked to be the
    same for every video).

Every problem with one file (unreadable, refused pickle, no features in it, not 2-D, no rows,
NaN/inf, the wrong dimension for its format) raises :class:`FeatureFileError` with a one-line
reason; the extract records it in ``failures.parquet`` and goes on.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geoworld_cli.errors import one_line
from geoworld_cli.features_import.safe_pickle import UnsafePickle, safe_load
from geoworld_cli.run.fingerprint import NotARegularFile, open_regular

FORMATS = ("auto", "crosstask", "s3d", "generic")
#: The per-second dimension each named release has (None: any, consistent across videos).
FORMAT_DIM: dict[str, int | None] = {"crosstask": 3200, "s3d": 512, "generic": None, "auto": None}
#: Keys under which a dict / archive may hold the features (``frames_features``: PDPP / P3IV).
FEATURE_KEYS = ("frames_features", "features")

#: Most bytes one ``.npz`` member may inflate to (a compressed member is not bounded by the
#: file's size; an hour of 3200-d float32 features is 46 MB).
MAX_MEMBER_BYTES = 256 << 20

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"
PARQUET_MAGIC = b"PAR1"
#: Pickle streams start with PROTO (protocol >= 2) or, for protocols 0/1, with MARK, EMPTY_DICT,
#: EMPTY_LIST or DICT ('(', '}', ']', 'd').
PICKLE_FIRST = (b"\x80", b"(", b"}", b"]", b"d")


class FeatureFileError(Exception):
    """One video's feature file cannot be used (the message is the one-line reason: control
    characters of file names in it are escaped)."""

    def __init__(self, message: str):
        super().__init__(one_line(str(message)))


@dataclass(frozen=True)
class VideoFeatures:
    """One video's features: ``array`` (seconds, D) float32, one row per second, and what the
    file turned out to be (``kind``: crosstask / s3d / generic; ``container``: npy, npz,
    pickle, npy-pickle, safetensors, parquet)."""

    array: np.ndarray
    kind: str
    container: str

    @property
    def source(self) -> str:
        return f"{self.kind}:{self.container}"


def sniff(head: bytes) -> str:
    """The container of a file from its first bytes: npy, npz, parquet, safetensors, pickle or
    unknown."""
    if head.startswith(NPY_MAGIC):
        return "npy"
    if head.startswith(ZIP_MAGIC):
        return "npz"
    if head.startswith(PARQUET_MAGIC):
        return "parquet"
    if len(head) >= 9 and head[8:9] == b"{":
        return "safetensors"  # little-endian u64 header length, then a JSON header
    if head[:1] in PICKLE_FIRST:
        return "pickle"
    return "unknown"


def read_feature_file(path: Path, fmt: str = "auto") -> VideoFeatures:
    """Read, check and convert one per-video feature file (FeatureFileError on any problem)."""
    try:
        with os.fdopen(open_regular(path), "rb") as f:
            data = f.read()
    except NotARegularFile:
        raise FeatureFileError(
            f"{path}: not a regular file (a FIFO, a device or a link to one); not read"
        ) from None
    except OSError as e:
        raise FeatureFileError(f"unreadable feature file {path}: {e.strerror or e}") from None
    container = sniff(data[:16])
    try:
        obj, container = _load(data, container)
    except UnsafePickle as e:
        raise FeatureFileError(f"{path}: {e}") from None
    except FeatureFileError as e:
        raise FeatureFileError(f"{path}: {e}") from None
    except Exception as e:  # a corrupt file: any error of the parser is "unreadable"
        raise FeatureFileError(
            f"{path}: unreadable {container} file ({type(e).__name__}: {_short(e)})"
        ) from None
    array, from_dict = _features_of(obj, path)
    kind = _kind(array, from_dict, container)
    _check_format(path, fmt, kind, container, array)
    return VideoFeatures(check_array(array, path), kind, container)


def check_array(array: Any, path: object) -> np.ndarray:
    """(seconds, D) finite float32 from ``array``, or FeatureFileError saying what is wrong."""
    if not isinstance(array, np.ndarray):
        raise FeatureFileError(f"{path}: features are a {type(array).__name__}, not an array")
    if array.dtype.kind not in "fiu":
        raise FeatureFileError(f"{path}: features have dtype {array.dtype}, expected numbers")
    if array.ndim != 2:
        raise FeatureFileError(
            f"{path}: features have shape {tuple(array.shape)}, expected (seconds, D)"
        )
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise FeatureFileError(f"{path}: features have shape {tuple(array.shape)} (empty)")
    out = np.ascontiguousarray(array, dtype=np.float32)
    finite = np.isfinite(out)
    if not finite.all():
        rows = np.flatnonzero(~finite.all(axis=1))
        raise FeatureFileError(
            f"{path}: {rows.size} second(s) hold NaN or inf (first: second {int(rows[0])})"
        )
    return out


# ---------------------------------------------------------------------------- containers
def _load(data: bytes, container: str) -> tuple[Any, str]:
    """The object a file holds: an array or a dict of them; and the container it came from."""
    if container == "npy":
        obj, pickled = _read_npy(io.BytesIO(data))
        return obj, "npy-pickle" if pickled else "npy"
    if container == "npz":
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            members = {n[: -len(".npy")] if n.endswith(".npy") else n: n for n in z.namelist()}
            named = [k for k in FEATURE_KEYS if k in members]
            if not named and len(members) != 1:
                raise FeatureFileError(
                    f"npz archive holds {len(members)} arrays ({', '.join(sorted(members)[:6])})"
                    f", none named {' or '.join(FEATURE_KEYS)}"
                )
            key = named[0] if named else next(iter(members))
            size = z.getinfo(members[key]).file_size  # zipfile reads no more than this
            if size > MAX_MEMBER_BYTES:
                raise FeatureFileError(
                    f"npz member {_short(members[key], 60)} inflates to {size:,} bytes, more "
                    f"than {MAX_MEMBER_BYTES:,} (a feature array is a few MB)"
                )
            with z.open(members[key]) as f:
                arr, _ = _read_npy(io.BytesIO(f.read()))
            return {key: arr}, "npz"
    if container == "safetensors":
        from safetensors.numpy import load

        return load(data), "safetensors"
    if container == "pickle":
        return safe_load(io.BytesIO(data)), "pickle"
    if container == "parquet":
        raise FeatureFileError(
            "a Parquet file among per-video files; give a Parquet table of all videos as "
            "--features-dir TABLE.parquet"
        )
    # the content is never quoted: the file may be a link to any file the user can read
    raise FeatureFileError(
        "not a NumPy (.npy/.npz), pickle or safetensors file (unrecognised first bytes)"
    )


def _read_npy(fp: io.BytesIO) -> tuple[Any, bool]:
    """An ``.npy`` stream: (numeric array, False), or (the pickled object it holds, True)."""
    from numpy.lib import format as npf

    start = fp.tell()
    version = npf.read_magic(fp)
    if version == (1, 0):
        shape, _, dtype = npf.read_array_header_1_0(fp)
    else:
        shape, _, dtype = npf.read_array_header_2_0(fp)
    if not dtype.hasobject:
        # numpy allocates the declared shape before it reads the data: bound it by the bytes
        # that follow the header
        declared = math.prod(shape) * dtype.itemsize
        left = len(fp.getbuffer()) - fp.tell()
        if declared > left:
            raise FeatureFileError(
                f"the .npy header declares {_shape_text(shape)} {dtype} ({declared:,} bytes), "
                f"the file holds {left:,} bytes of data"
            )
        fp.seek(start)
        return npf.read_array(fp, allow_pickle=False), False
    obj = safe_load(fp)  # numpy writes object arrays as one pickle after the header
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject and obj.shape == ():
        obj = obj.item()  # np.save(path, a_dict) → a 0-d object array holding the dict
    return obj, True


def _features_of(obj: Any, path: Path) -> tuple[Any, bool]:
    """The features inside what a file holds; True when they came out of a dict."""
    if isinstance(obj, dict):
        for key in FEATURE_KEYS:
            for k in (key, key.encode()):
                if k in obj:
                    return obj[k], True
        arrays = [k for k, v in obj.items() if isinstance(v, np.ndarray)]
        if len(arrays) == 1:
            return obj[arrays[0]], True
        # keys are the file's content: at most 8, each cut to 40 characters
        keys = ", ".join(_short(k, 40) for k in sorted(str(k) for k in obj)[:8])
        more = f" and {len(obj) - 8:,} more" if len(obj) > 8 else ""
        raise FeatureFileError(
            f"{path}: no 'frames_features' in the file's dict (keys: {keys}{more})"
        )
    return obj, False


def _kind(array: Any, from_dict: bool, container: str) -> str:
    if from_dict and container in ("pickle", "npy-pickle", "npz"):
        return "s3d"
    if container == "npy" and getattr(array, "ndim", 0) == 2 and array.shape[1] == 3200:
        return "crosstask"
    return "generic"


def _check_format(path: Path, fmt: str, kind: str, container: str, array: Any) -> None:
    """FeatureFileError when the file is not what ``fmt`` promises."""
    if fmt == "crosstask" and container != "npy":
        raise FeatureFileError(
            f"{path}: a {container} file, expected a CrossTask release .npy array (seconds, "
            "3200); for PDPP's S3D files use --features-format s3d (or auto)"
        )
    if fmt == "s3d" and kind != "s3d":
        raise FeatureFileError(
            f"{path}: a {container} file without a 'frames_features' dict, expected an S3D "
            "file of CrossTask_s3d.zip / COIN_s3d.zip; use --features-format generic or auto"
        )
    if fmt == "generic" and container in ("pickle", "npy-pickle"):
        raise FeatureFileError(
            f"{path}: a pickled file; the generic format is .npy / .npz / .safetensors arrays "
            "(use --features-format s3d or auto for PDPP's pickled S3D files)"
        )
    want = FORMAT_DIM.get(fmt)
    shape = getattr(array, "shape", ())
    if want is not None and len(shape) == 2 and shape[1] != want:
        raise FeatureFileError(
            f"{path}: features are {shape[1]}-d, the {fmt} format has {want}-d vectors "
            "(use --features-format generic for other features)"
        )


def _shape_text(shape: tuple) -> str:
    text = str(tuple(shape))
    return text if len(text) <= 60 else text[:57] + "..."


def _short(e: object, limit: int = 200) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
