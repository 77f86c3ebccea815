"""``pixels``: a weight-free baseline encoder (no training, no download).

What it is, honestly: every frame is downsampled to ``size`` × ``size`` RGB (antialiased
bilinear resize on the uint8 frame, i.e. PIL's triangle filter, as torchvision resizes uint8
images), scaled to [0, 1], centred (minus 0.5) and flattened; the clip vector is the mean over
frames, multiplied by a fixed Gaussian random matrix of shape (3·size², dim) with entries
N(0, 1/dim), drawn from numpy's PCG64 generator with ``seed`` (identical on every platform and
run). By the Johnson–Lindenstrauss lemma the projection approximately preserves Euclidean
distances between the downsampled mean frames (within a few per cent for dim ≳ 1000, coarser
for smaller dim), so observations that look alike get nearby vectors. It knows nothing about
objects or actions: it is for the embedded procedural demo, whose worlds are told apart by
colour and layout, and for fast CPU tests. Because the temporal pooling is a mean and the
projection is linear, ``clip`` and ``image`` modes give the same vector for the same frames.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from geoworld_cli.encoders.base import Encoder, EncoderInfo, Mode
from geoworld_cli.errors import ConfigError

VERSION = "1"


def projection_matrix(in_dim: int, dim: int, seed: int) -> np.ndarray:
    """The fixed (in_dim, dim) float32 projection: N(0, 1/dim) entries from PCG64(seed)."""
    rng = np.random.Generator(np.random.PCG64(seed))
    return (rng.standard_normal((in_dim, dim)) / np.sqrt(dim)).astype(np.float32)


class PixelsEncoder(Encoder):
    """Seeded random projection of downsampled frames, mean-pooled over time; dim ``dim``."""

    name = "pixels"
    light = True

    def __init__(
        self, dim: int = 256, size: int = 32, seed: int = 0, device: str = "cpu", dtype="fp32"
    ):
        super().__init__(device=device, dtype="fp32")
        if dtype != "fp32":
            raise ConfigError(f"encoder 'pixels' computes in fp32 only; got dtype = {dtype!r}")
        if dim < 1:
            raise ConfigError(f"invalid pixels dim = {dim!r}: expected a positive integer")
        if size < 1:
            raise ConfigError(f"invalid pixels size = {size!r}: expected a positive integer")
        self.dim = dim
        self.size = size
        self.seed = seed
        in_dim = 3 * size * size
        self.matrix = torch.from_numpy(projection_matrix(in_dim, dim, seed)).to(self.device)

    def preprocess(self, clips: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) uint8 → (B, T, 3, size, size) float32 in [0, 1].

        The resize runs on uint8 (torch's vectorised antialiasing path, several times faster
        than on float), so the extract's encoder keeps up with the decoder.
        """
        b, t = clips.shape[:2]
        x = clips.reshape(b * t, *clips.shape[2:])
        if x.shape[-2:] != (self.size, self.size):
            x = F.interpolate(
                x, size=(self.size, self.size), mode="bilinear", antialias=True, align_corners=False
            )
        x = x.to(torch.float32) / 255.0
        return x.reshape(b, t, 3, self.size, self.size)

    def embed(self, inputs: torch.Tensor, mode: Mode = "clip") -> torch.Tensor:
        with torch.inference_mode():
            x = inputs.to(self.device, torch.float32)
            mean_frame = x.mean(dim=1).flatten(1) - 0.5
            return (mean_frame @ self.matrix).float().cpu()

    def encode_tokens(self, clips: torch.Tensor, mode: Mode = "clip") -> torch.Tensor:
        """(B, T, dim): one projected vector per frame (the 'grid' is the time axis)."""
        with torch.inference_mode():
            x = self.preprocess(clips).to(self.device)
            return ((x.flatten(2) - 0.5) @ self.matrix).float().cpu()

    def info(self) -> EncoderInfo:
        return EncoderInfo(
            self.name, VERSION, self.dim, {"dim": self.dim, "size": self.size, "seed": self.seed}
        )
