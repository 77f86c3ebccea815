"""World-model checkpoints: safetensors (never pickle) with the ModelConfig as metadata.

Metadata keys: ``format`` = "geoworld-world-model", ``format_version``, ``model_config`` (the
JSON of :meth:`ModelConfig.to_dict`). Every tensor of the state dict is stored, including the
EMA target projection and log c, so a reload predicts and plans exactly like the saved model.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open

from geoworld_cli.errors import ConfigError, RunError
from geoworld_cli.models.config import ModelConfig
from geoworld_cli.models.world_model import WorldModel
from geoworld_cli.run.atomic import atomic_write_bytes

FORMAT = "geoworld-world-model"
FORMAT_VERSION = "1"


def save_world_model(model: WorldModel, path: str | Path) -> Path:
    """Write ``model`` to ``path`` atomically (a reader never sees a half-written file)."""
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": json.dumps(model.config.to_dict(), sort_keys=True),
    }
    atomic_write_bytes(path, safetensors_bytes(tensors, metadata))
    return path


def safetensors_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """The safetensors file of ``tensors`` and ``metadata``, the same bytes for the same input.

    ``safetensors`` writes the metadata from a Rust hash map, whose order changes from one call
    to the next (identical runs gave different files); the header is rewritten here with the
    metadata keys sorted and the tensors in the order of their data, which stays as written.
    """
    from safetensors.torch import save

    blob = save(tensors, metadata=metadata)
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    out: dict = {} if meta is None else {"__metadata__": dict(sorted(meta.items()))}
    for name in sorted(header, key=lambda k: (header[k]["data_offsets"], k)):
        out[name] = header[name]
    text = json.dumps(out, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the data stays 8-byte aligned, as safetensors keeps it
    return len(text).to_bytes(8, "little") + text + blob[8 + n :]


def read_model_config(path: str | Path) -> ModelConfig:
    """The ModelConfig stored in a checkpoint (reads the header only)."""
    return _read(Path(path), header_only=True)[0]


def load_world_model(path: str | Path, map_location: str | torch.device = "cpu") -> WorldModel:
    """Rebuild the saved WorldModel on ``map_location``.

    Raises RunError when the file is missing, is not a safetensors world-model checkpoint, or
    its tensors do not match the shapes its config implies; ConfigError when the stored config
    is invalid.
    """
    path = Path(path)
    config, tensors = _read(path, header_only=False)
    with torch.device("meta"):
        expected = WorldModel(config).state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise RunError(
            f"{path}: checkpoint does not match its model config: "
            f"missing tensors {missing[:3]}, unexpected tensors {extra[:3]}"
        )
    for key, ref in expected.items():
        if tuple(tensors[key].shape) != tuple(ref.shape):
            raise RunError(
                f"{path}: tensor '{key}' has shape {tuple(tensors[key].shape)}, but the model "
                f"config implies {tuple(ref.shape)}"
            )
    dtype = next(t.dtype for k, t in tensors.items() if k.startswith("predictor."))
    model = WorldModel(config)  # float32, with the curvature's log c in float64
    if dtype != torch.float32:
        model = model.to(dtype)
    model.load_state_dict(tensors, strict=True)
    return model.to(map_location)


def count_parameters(config: ModelConfig, trainable_only: bool = True) -> int:
    """Number of parameters of ``WorldModel(config)``, built on the meta device (no memory).

    ``trainable_only`` leaves out the EMA target projection (a copy, updated without grad).
    """
    with torch.device("meta"):
        model = WorldModel(config)
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def _read(path: Path, header_only: bool) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    if not path.is_file():
        raise RunError(f"{path}: model checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            header = {k: (f.get_slice(k).get_dtype(), f.get_slice(k).get_shape()) for k in f.keys()}
            config = _config_from_metadata(path, meta)
            check_header(path, config, header)  # before any tensor is read or model built
            tensors = {} if header_only else {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, TypeError) as e:
        raise RunError(f"{path}: not a safetensors checkpoint ({e})") from e
    return config, tensors


#: safetensors dtypes a world model may be stored in (one of them for every tensor).
FLOAT_DTYPES = ("F32", "F16", "BF16", "F64")
#: Tensors kept in float64 whatever the model's dtype (the curvature's log c, a scalar).
FLOAT64_KEYS = ("geometry.log_c",)


def check_header(path: Path, config: ModelConfig, header: dict[str, tuple[str, list[int]]]) -> None:
    """Check the tensors' dtypes and key shapes against the stored config (RunError otherwise).

    Reads only the header (names, dtypes, shapes), so a checkpoint whose metadata claims a huge
    model, or whose tensors are integers, is refused before anything is built or loaded.
    """
    dtypes = {dtype for key, (dtype, _) in header.items() if key not in FLOAT64_KEYS}
    dtypes |= {header[k][0] for k in FLOAT64_KEYS if k in header and header[k][0] != "F64"}
    if not dtypes <= set(FLOAT_DTYPES) or len(dtypes) > 1:
        raise RunError(
            f"{path}: checkpoint tensors have dtypes {sorted(dtypes)}; expected one floating "
            f"dtype ({', '.join(FLOAT_DTYPES)})"
        )
    blocks = {k.split(".")[2] for k in header if k.startswith("predictor.blocks.")}
    if len(blocks) != config.depth:
        raise RunError(
            f"{path}: model_config says depth {config.depth}, but the checkpoint holds "
            f"{len(blocks)} predictor blocks"
        )
    expected = {
        "projection.linear.weight": [config.state_dim, config.feature_dim],
        "predictor.state_encoder.weight": [config.width, config.state_dim],
    }
    for key, shape in expected.items():
        got = header.get(key, (None, None))[1]
        if got is not None and list(got) != shape:
            raise RunError(
                f"{path}: tensor '{key}' has shape {tuple(got)}, but model_config implies "
                f"{tuple(shape)}"
            )


def _config_from_metadata(path: Path, meta: dict[str, str]) -> ModelConfig:
    if meta.get("format") != FORMAT or "model_config" not in meta:
        raise RunError(
            f"{path}: safetensors file without GeoWorld model metadata "
            f"(expected format '{FORMAT}' and a 'model_config' entry)"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise RunError(
            f"{path}: checkpoint format version {meta.get('format_version')!r}, "
            f"this version reads {FORMAT_VERSION!r}"
        )
    try:
        values = json.loads(meta["model_config"])
    except (json.JSONDecodeError, RecursionError) as e:
        raise RunError(f"{path}: model_config metadata is not valid JSON ({e})") from e
    try:
        config = ModelConfig.from_dict(values, source=f"{path} model_config")
        config.validate(complete=True)
    except ConfigError as e:
        raise ConfigError(str(e) if str(path) in str(e) else f"{path}: {e}") from e
    return config
