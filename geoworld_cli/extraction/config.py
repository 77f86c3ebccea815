"""``ExtractConfig``: the options of ``geoworld extract`` (TOML table ``[extract]``), their
defaults per dataset and observation mode, and their checks."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from geoworld_cli.config import check, check_between, check_seed
from geoworld_cli.errors import ConfigError

DEFAULT_FRAMES = {"clip": 8, "image": 1}
#: Bounds of the options that size memory: frames per clip, and frames decoded per batch.
MAX_FRAMES = 256
MAX_FRAMES_PER_BATCH = 16384
#: Seconds; real steps last ~10 s (PDPP observes 3 s from a step's start), the procedural
#: world's last about one second, so its windows are shorter.
DEFAULT_WINDOW = {"clip": 3.0, "image": 2.0}
DEFAULT_WINDOW_SYNTHETIC = {"clip": 0.5, "image": 0.5}


@dataclass
class ExtractConfig:
    """Options of ``geoworld extract`` (TOML table ``[extract]``).

    ``encoder`` None → ``vjepa2`` for crosstask/coin, ``pixels`` for synthetic. ``split`` None →
    ``pdpp``, falling back to ``random`` (with a notice) when the PDPP split files are absent.
    ``frames``/``window`` None → 8 frames in 3.0 s (clip mode), 1 frame (image mode; ``window``
    2.0 s is the spread when several frames are asked for); for ``synthetic`` the window is 0.5 s
    in both modes (its steps last about a second).
    """

    dataset: Literal["crosstask", "coin", "synthetic"] = "synthetic"
    data_root: Path | None = None
    vocabulary: str | None = None
    split: str | None = None
    split_files: list[Path] | None = None
    split_seed: int = 0
    encoder: str | None = None
    encoder_path: str | None = None
    pooling: Literal["mean", "attentive"] = "mean"
    pixels_dim: int = 256
    pixels_size: int = 32
    device: str = "cpu"
    dtype: Literal["fp32", "bf16"] = "fp32"
    obs: Literal["clip", "image"] = "clip"
    frames: int | None = None
    window: float | None = None
    end_tolerance: float = 1.0
    batch_size: int = 32
    part_videos: int = 16
    backend: Literal["auto", "decord", "pyav"] = "auto"
    shard: str | None = None
    # encoder = "precomputed" (geoworld_cli/features_import): per-second features from files
    features_dir: Path | None = None
    features_format: Literal["auto", "crosstask", "s3d", "generic"] = "auto"
    feature_window: int = 3
    feature_pooling: Literal["concat", "mean"] = "concat"

    def validate(self) -> None:
        from geoworld_cli.encoders.registry import check_name

        if self.data_root is None:
            raise ConfigError("extract needs --data-root (the dataset folder)")
        if self.encoder is None:
            self.encoder = "pixels" if self.dataset == "synthetic" else "vjepa2"
        check_name(self.encoder)
        if self.frames is None:
            self.frames = DEFAULT_FRAMES[self.obs]
        if self.window is None:
            table = DEFAULT_WINDOW_SYNTHETIC if self.dataset == "synthetic" else DEFAULT_WINDOW
            self.window = table[self.obs]
        check(self.frames >= 1, "frames", self.frames, "an integer >= 1")
        check(self.window > 0, "window", self.window, "a positive number of seconds")
        check(self.end_tolerance >= 0, "end_tolerance", self.end_tolerance, "seconds >= 0")
        check(self.batch_size >= 1, "batch_size", self.batch_size, "an integer >= 1")
        check(self.part_videos >= 1, "part_videos", self.part_videos, "an integer >= 1")
        check(self.pixels_dim >= 1, "pixels_dim", self.pixels_dim, "an integer >= 1")
        check(self.pixels_size >= 1, "pixels_size", self.pixels_size, "an integer >= 1")
        self._check_bounds()
        check_between(self.feature_window, "feature_window", 1, 600)
        if self.shard is not None:
            parse_shard(self.shard)
        if self.encoder == "precomputed":
            from geoworld_cli.features_import.config import validate_precomputed

            validate_precomputed(self)
        if self.encoder == "vjepa2" and not self.encoder_path:
            from geoworld_cli.encoders.vjepa2 import MISSING_WEIGHTS_HELP

            raise ConfigError(MISSING_WEIGHTS_HELP)

    def _check_bounds(self) -> None:
        """Upper bounds of the options that size memory (decoded frames held per batch)."""
        check_between(self.frames, "frames", 1, MAX_FRAMES)
        check_between(self.window, "window", 0.0, 3600.0, "a number of seconds")
        check_between(self.end_tolerance, "end_tolerance", 0.0, 3600.0, "a number of seconds")
        check_between(self.batch_size, "batch_size", 1, 4096)
        check(
            self.frames * self.batch_size <= MAX_FRAMES_PER_BATCH,
            "batch_size",
            self.batch_size,
            f"frames x batch_size <= {MAX_FRAMES_PER_BATCH} (frames = {self.frames})",
        )
        check_between(self.part_videos, "part_videos", 1, 100_000)
        check_between(self.pixels_dim, "pixels_dim", 1, 65536)
        check_between(self.pixels_size, "pixels_size", 1, 1024)
        check_seed(self.split_seed, "split_seed")

    def encoder_options(self) -> dict[str, Any]:
        """Keyword options for ``get_encoder(self.encoder, ...)``."""
        if self.encoder == "pixels":
            return {"dim": self.pixels_dim, "size": self.pixels_size, "device": self.device}
        if self.encoder == "vjepa2":
            return {
                "path": self.encoder_path,
                "pooling": self.pooling,
                "device": self.device,
                "dtype": self.dtype,
            }
        if self.encoder == "precomputed":
            return {}
        return {"device": self.device, "dtype": self.dtype}


def parse_shard(shard: str) -> tuple[int, int]:
    """``"I/N"`` → (I, N) with 0 <= I < N; ``"auto"`` reads torchrun's RANK and WORLD_SIZE."""
    if shard == "auto":
        rank, world = os.environ.get("RANK"), os.environ.get("WORLD_SIZE")
        if rank is None or world is None:
            raise ConfigError(
                "--shard auto needs RANK and WORLD_SIZE in the environment (torchrun sets them)"
            )
        shard = f"{rank}/{world}"
    i, sep, n = shard.partition("/")
    if not sep or not i.strip().isdigit() or not n.strip().isdigit():
        raise ConfigError(f"invalid shard = {shard!r}: expected I/N such as 0/4, or auto")
    i_, n_ = int(i), int(n)
    if n_ < 1 or not 0 <= i_ < n_:
        raise ConfigError(f"invalid shard = {shard!r}: expected 0 <= I < N")
    return i_, n_
