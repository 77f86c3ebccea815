"""One entry point for every dataset: ``load_dataset(name, data_root)``.

``crosstask`` and ``coin`` go to their readers; ``synthetic`` datasets (written by ``geoworld
synth``) use either layout, detected from the files present: ``tasks_primary.txt`` means the
CrossTask layout, ``COIN.json`` (or a ``.json`` file given directly) the COIN layout. The result
is the same :class:`ProcedureDataset` with ``name="synthetic"``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from geoworld_cli.data import coin, crosstask
from geoworld_cli.data.types import DATASETS, ProcedureDataset
from geoworld_cli.errors import ConfigError, DataError


def load_dataset(
    name: str,
    data_root: str | os.PathLike[str],
    vocabulary: str | None = None,
    sort: bool = False,
) -> ProcedureDataset:
    """Read a dataset's annotations into the common form.

    Args:
        name: one of :data:`~geoworld_cli.data.types.DATASETS` (crosstask, coin, synthetic).
        data_root: the dataset folder (COIN: the folder holding ``COIN.json`` or the JSON file).
        vocabulary: CrossTask "merged" (105 classes, the default) or "task" (133); COIN only
            has "coin" (778 classes; ``None`` means it).
        sort: sort each video's segments by (start, end) instead of keeping file order.

    Raises:
        ConfigError: unknown dataset name or vocabulary.
        DataError: a missing or malformed file (names the file and line/key).
    """
    root = Path(data_root)
    if name == "crosstask":
        return crosstask.load_crosstask(root, vocabulary=vocabulary, sort=sort)
    if name == "coin":
        return coin.load_coin(root, vocabulary=vocabulary, sort=sort)
    if name == "synthetic":
        layout = detect_layout(root)
        if layout == "crosstask":
            ds = crosstask.load_crosstask(root, vocabulary=vocabulary, sort=sort)
        else:
            ds = coin.load_coin(root, vocabulary=vocabulary, sort=sort)
        return dataclasses.replace(ds, name="synthetic")
    raise ConfigError(f"dataset: unknown dataset {name!r}; expected one of {', '.join(DATASETS)}")


def detect_layout(root: Path) -> str:
    """The annotation layout of ``root``: "crosstask" or "coin" (one of
    :data:`~geoworld_cli.data.types.LAYOUTS`), from the files present (see module docstring)."""
    if root.is_file() and root.suffix == ".json":
        return "coin"
    if (root / "tasks_primary.txt").is_file():
        return "crosstask"
    if (root / "COIN.json").is_file():
        return "coin"
    if not root.exists():
        raise DataError(root, None, "dataset folder does not exist")
    raise DataError(
        root,
        None,
        "not a dataset folder: expected tasks_primary.txt (CrossTask layout) or COIN.json "
        "(COIN layout)",
    )
