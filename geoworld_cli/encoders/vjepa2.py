"""``vjepa2``: the V-JEPA 2 video encoder through Hugging Face ``transformers``.

Loads ``VJEPA2Model`` (or, for attentive pooling, ``VJEPA2ForVideoClassification``, whose
checkpoints carry a trained attentive pooler) from ``path``: a local folder written by
``save_pretrained`` or a hub id such as ``facebook/vjepa2-vitl-fpc64-256``. Only the vision
encoder runs (``skip_predictor=True``); its output is already final-LayerNorm'd.

Preprocessing is done in plain torch, matching ``VJEPA2VideoProcessor`` (which would need
torchvision): resize the shorter edge to int(crop · 256 / 224) (bilinear, antialiased, on the
uint8 frames as the processor does), centre crop to crop × crop (RoPE positions assume exactly
this size), scale to [0, 1], normalise with the ImageNet mean and std.

Modes: ``clip`` encodes the T frames as one video (T is padded to a multiple of the tubelet
size by repeating the last frame); ``image`` encodes every frame alone, repeated to fill a
tubelet (as V-JEPA 2-AC encodes single frames), and averages the per-frame vectors. Pooling:
``mean`` over tokens, or ``attentive`` (the checkpoint's attentive pooler).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch

from geoworld_cli.encoders.base import Encoder, EncoderInfo, Mode, resize_shorter_center_crop
from geoworld_cli.errors import ConfigError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Pooling = Literal["mean", "attentive"]

HUB_EXAMPLE = "facebook/vjepa2-vitl-fpc64-256"

MISSING_WEIGHTS_HELP = (
    "encoder 'vjepa2' needs its weights: pass --encoder-path DIR (a folder saved with "
    "save_pretrained, holding config.json and model.safetensors) or --encoder-path HUB_ID "
    f"(e.g. {HUB_EXAMPLE}; downloads about 1.3 GB, needs network access the first time). "
    "For a weight-free run use --encoder pixels"
)


def load_vjepa2(path: str, pooling: Pooling = "mean"):
    """Load the model from a local folder or a hub id; ConfigError saying what to pass."""
    import transformers

    cls = (
        transformers.VJEPA2ForVideoClassification
        if pooling == "attentive"
        else transformers.VJEPA2Model
    )
    local = Path(path).expanduser()
    looks_local = local.exists() or path.startswith((".", "/", "~")) or path.count("/") > 1
    if looks_local:
        if not local.is_dir():
            raise ConfigError(f"--encoder-path {path}: no such folder. {MISSING_WEIGHTS_HELP}")
        missing = [n for n in ("config.json",) if not (local / n).is_file()]
        if not any((local / n).is_file() for n in _WEIGHT_FILES) and not any(
            local.glob("model-*.safetensors")
        ):
            missing.append("model.safetensors")
        if missing:
            raise ConfigError(
                f"--encoder-path {path}: folder lacks {', '.join(missing)}; expected a "
                f"V-JEPA 2 checkpoint saved with save_pretrained. {MISSING_WEIGHTS_HELP}"
            )
        source = str(local)
    else:
        source = path
    try:
        config = transformers.AutoConfig.from_pretrained(source)
    except OSError as e:
        raise ConfigError(
            f"--encoder-path {path}: cannot load a config ({_one_line(e)}). If the hub is "
            "unreachable, download the checkpoint where there is network (e.g. `hf download "
            f"{HUB_EXAMPLE} --local-dir DIR`) and pass --encoder-path DIR. {MISSING_WEIGHTS_HELP}"
        ) from e
    if getattr(config, "model_type", None) != "vjepa2":
        raise ConfigError(
            f"--encoder-path {path}: model_type is {getattr(config, 'model_type', None)!r}, "
            "expected 'vjepa2'"
        )
    if pooling == "attentive" and not any(
        "Classification" in a for a in (getattr(config, "architectures", None) or [])
    ):
        raise ConfigError(
            f"--encoder-path {path}: attentive pooling needs a checkpoint with a trained "
            "attentive pooler (VJEPA2ForVideoClassification, e.g. "
            "facebook/vjepa2-vitl-fpc16-256-ssv2); this one has none. Use --pooling mean"
        )
    log = transformers.utils.logging
    verbosity, bars = log.get_verbosity(), log.is_progress_bar_enabled()
    log.set_verbosity_error()  # no load report or progress bar on stderr
    log.disable_progress_bar()
    try:
        model, loading = cls.from_pretrained(source, output_loading_info=True)
    except OSError as e:
        raise ConfigError(
            f"--encoder-path {path}: cannot load the weights ({_one_line(e)}). "
            + MISSING_WEIGHTS_HELP
        ) from e
    finally:
        log.set_verbosity(verbosity)
        if bars:
            log.enable_progress_bar()
    # the predictor is never run, so its weights may be absent (classification checkpoints)
    missing = [k for k in loading.get("missing_keys", []) if "predictor." not in k]
    if missing:
        raise ConfigError(
            f"--encoder-path {path}: the checkpoint lacks {len(missing)} encoder weight(s) "
            f"(e.g. {sorted(missing)[0]}); it is not a complete V-JEPA 2 checkpoint"
        )
    return model


_WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")


class VJEPA2Encoder(Encoder):
    """V-JEPA 2 vision features, pooled to (B, hidden_size)."""

    name = "vjepa2"

    def __init__(
        self,
        path: str | None = None,
        pooling: Pooling = "mean",
        device: str = "cpu",
        dtype: str = "fp32",
    ):
        super().__init__(device=device, dtype=dtype)
        if not path:
            raise ConfigError(MISSING_WEIGHTS_HELP)
        if pooling not in ("mean", "attentive"):
            raise ConfigError(f"invalid pooling = {pooling!r}: expected 'mean' or 'attentive'")
        self.path = str(path)
        self.pooling = pooling
        model = load_vjepa2(self.path, pooling)
        model.eval()
        self.model = model.to(self.device, self.dtype)
        self.backbone = model.vjepa2 if pooling == "attentive" else model
        cfg = model.config
        self.config = cfg
        self.crop = int(cfg.crop_size)
        self.resize_to = int(self.crop * 256 / 224)
        self.tubelet = int(cfg.tubelet_size)
        self.dim = int(cfg.hidden_size)
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1)

    def preprocess(self, clips: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) uint8 → (B, T, 3, crop, crop) float32, ImageNet-normalised."""
        b, t = clips.shape[:2]
        x = clips.reshape(b * t, *clips.shape[2:])
        x = resize_shorter_center_crop(x, self.resize_to, self.crop).to(torch.float32) / 255.0
        x = x.reshape(b, t, 3, self.crop, self.crop)
        return (x - self._mean) / self._std

    def _pad_time(self, x: torch.Tensor) -> torch.Tensor:
        """Repeat the last frame so that T is a multiple of the tubelet size."""
        t = x.shape[1]
        rem = (-t) % self.tubelet
        if rem:
            x = torch.cat([x, x[:, -1:].expand(-1, rem, -1, -1, -1)], dim=1)
        return x

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, crop, crop) → last_hidden_state (B, N, hidden) in the model dtype."""
        x = x.to(self.device, self.dtype)
        return self.backbone(pixel_values_videos=x, skip_predictor=True).last_hidden_state

    def _pool(self, tokens: torch.Tensor) -> torch.Tensor:
        if self.pooling == "attentive":
            return self.model.pooler(tokens)
        return tokens.mean(dim=1)

    def _as_frames(self, x: torch.Tensor) -> torch.Tensor:
        """Image mode: (B, T, ...) → (B·T, tubelet, ...), each frame repeated to a tubelet."""
        b, t = x.shape[:2]
        return x.reshape(b * t, 1, *x.shape[2:]).expand(-1, self.tubelet, -1, -1, -1)

    def embed(self, inputs: torch.Tensor, mode: Mode = "clip") -> torch.Tensor:
        b, t = inputs.shape[:2]
        with torch.inference_mode():
            if mode == "image":
                pooled = self._pool(self._tokens(self._as_frames(inputs)))
                pooled = pooled.reshape(b, t, -1).float().mean(dim=1)
            else:
                pooled = self._pool(self._tokens(self._pad_time(inputs))).float()
        return pooled.cpu()

    def encode_tokens(self, clips: torch.Tensor, mode: Mode = "clip") -> torch.Tensor:
        """(B, N, hidden) tokens; image mode averages the per-frame token grids."""
        x = self.preprocess(clips)
        b, t = x.shape[:2]
        with torch.inference_mode():
            if mode == "image":
                tok = self._tokens(self._as_frames(x)).float()
                tok = tok.reshape(b, t, *tok.shape[1:]).mean(dim=1)
            else:
                tok = self._tokens(self._pad_time(x)).float()
        return tok.cpu()

    def info(self) -> EncoderInfo:
        import transformers

        commit = getattr(self.config, "_commit_hash", None)
        ver = f"transformers {transformers.__version__}; {self.config.name_or_path or self.path}"
        if commit:
            ver += f"@{commit}"
        return EncoderInfo(
            self.name,
            ver,
            self.dim,
            {
                "path": self.path,
                "pooling": self.pooling,
                "dtype": self.dtype_name,
                "crop_size": self.crop,
                "hidden_size": self.dim,
                "num_hidden_layers": int(self.config.num_hidden_layers),
            },
        )


def _one_line(e: BaseException, limit: int = 240) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
