"""Reading pickled NumPy data without running code from the file.

PDPP and P3IV read their S3D feature files with ``np.load(path, allow_pickle=True)``: the files
are pickled dicts (or ``.npy`` files holding a pickled object), and a pickle can call any
importable function while it loads. :func:`safe_loads` / :func:`load_pickle_file` use a
:class:`RestrictedUnpickler` instead: it admits only what NumPy arrays, dtypes and scalars need
to be rebuilt (the reconstruct helpers below), ``_codecs.encode`` (how protocol-2 pickles of
Python 3 spell ``bytes``) and the built-in containers, strings and numbers, which the pickle
opcodes build without naming a class. Any other global (``os.system``, ``builtins.eval``,
``subprocess.Popen``, a user class ...) is refused with :class:`UnsafePickle` *before* it is
looked up, so nothing from the file runs.

Python 2 pickles (the original P3IV files) are read with ``encoding="latin1"``, NumPy's advice
for arrays pickled by Python 2.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np


class UnsafePickle(ValueError):
    """The pickle names a global that is not on the allow list (message names it)."""


def _allowed() -> dict[tuple[str, str], Any]:
    """(module, name) -> the object the unpickler may return for it."""
    from numpy._core import multiarray, numeric

    table: dict[tuple[str, str], Any] = {}
    # numpy < 2 wrote ``numpy.core``, numpy >= 2 writes ``numpy._core``; both map to the same
    # functions (numpy.core is not imported: it is a deprecated alias in numpy 2)
    for core in ("numpy.core", "numpy._core"):
        table[(f"{core}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{core}.multiarray", "scalar")] = multiarray.scalar
        table[(f"{core}.numeric", "_frombuffer")] = numeric._frombuffer
    table[("numpy", "ndarray")] = np.ndarray
    table[("numpy", "dtype")] = np.dtype
    table[("_codecs", "encode")] = _latin1_encode
    return table


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it: a str back to the bytes it spells."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickle(f"_codecs.encode with unexpected arguments ({type(text).__name__})")
    return text.encode("latin1")


class RestrictedUnpickler(pickle.Unpickler):
    """A ``pickle.Unpickler`` whose ``find_class`` admits only the NumPy rebuild helpers."""

    _table: dict[tuple[str, str], Any] | None = None

    def find_class(self, module: str, name: str) -> Any:
        table = RestrictedUnpickler._table
        if table is None:
            table = RestrictedUnpickler._table = _allowed()
        obj = table.get((module, name))
        if obj is None:
            raise UnsafePickle(
                f"refused to unpickle global {module}.{name} (only numpy arrays, dtypes, "
                "dicts, lists, strings and numbers are read)"
            )
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickle("refused a pickle with persistent ids")


def safe_loads(data: bytes) -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler` (UnsafePickle for other globals)."""
    return safe_load(io.BytesIO(data))


def safe_load(fp) -> Any:
    """Unpickle one object from the binary file object ``fp``."""
    try:
        return RestrictedUnpickler(fp, encoding="latin1").load()
    except UnsafePickle:
        raise
    except Exception as e:  # a corrupt or hostile stream: any error is "unreadable"
        raise UnsafePickle(f"not a readable pickle ({type(e).__name__}: {e})") from None


def load_pickle_file(path: Path) -> Any:
    """The object pickled in ``path`` (UnsafePickle if it names a refused global)."""
    with open(path, "rb") as f:
        return safe_load(f)
