"""TaskNet weights on disk: ``NAME.safetensors`` (tensors only) + ``NAME.json`` beside it.

The JSON holds ``model_config`` (to rebuild the architecture), ``model_id`` /
``model_version``, and whatever the trainer records (``command``, ``seed``, ``metrics``,
``train_seconds`` ...). The safetensors header also carries the model config (so a weights
file alone is loadable). Both files are written to temporaries and renamed, so an
interrupted save never leaves a half-written file under the final name.
Nothing here unpickles: safetensors only.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from safetensors import safe_open
from safetensors.torch import load_file, save_file

from cloud_tasknet.model import TaskNet, TaskNetConfig
from perception_common.weights_path import resolve_weights

__all__ = ["WeightsError", "metadata_path", "save_tasknet", "read_metadata", "load_tasknet"]


class WeightsError(ValueError):
    """A weights file that cannot be used; the message says which and why."""


def metadata_path(weights_path: str | Path) -> Path:
    return Path(weights_path).with_suffix(".json")


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; weights are ordinary readable files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_tasknet(model: TaskNet, path: str | Path, metadata: dict | None = None) -> tuple[Path, Path]:
    """Write ``path`` (.safetensors) and its JSON metadata; returns both paths.
    ``metadata['model_version']`` defaults to the first 12 hex digits of the tensors' SHA-256."""
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    cfg = model.config.to_dict()
    _atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata={"model_config": json.dumps(cfg), "format": "door-fleet-tasknet-v1"}))
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    meta = dict(metadata or {})
    meta.setdefault("model_id", "tasknet")
    meta.setdefault("model_version", digest)
    meta["model_config"] = cfg
    meta["weights_file"] = path.name
    meta["weights_sha256_12"] = digest
    meta_path = metadata_path(path)
    _atomic_write(meta_path, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n"))
    return path, meta_path


def read_metadata(path: str | Path) -> dict:
    """The JSON beside ``path`` (empty dict if there is none); WeightsError if it is corrupt."""
    mp = metadata_path(path)
    if not mp.exists():
        return {}
    try:
        meta = json.loads(mp.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise WeightsError(f"{mp}: unreadable metadata ({e})") from None
    if not isinstance(meta, dict):
        raise WeightsError(f"{mp}: metadata must be a JSON object")
    return meta


def load_tasknet(path: str | Path) -> tuple[TaskNet, dict]:
    """-> (TaskNet in eval mode, metadata). WeightsError for a missing, corrupt or mismatched file."""
    path = resolve_weights(path)  # weights/<name>: the checkout's, $FLEET_WEIGHTS_DIR's or the wheel's
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file")
    meta = read_metadata(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        tensors = load_file(str(path))
    except Exception as e:  # safetensors raises its own error types for a bad header
        raise WeightsError(f"{path}: not a readable safetensors file ({e})") from None
    cfg_dict = meta.get("model_config")
    if cfg_dict is None and "model_config" in header:
        cfg_dict = json.loads(header["model_config"])
    try:
        cfg = TaskNetConfig.from_dict(cfg_dict or {})
    except (TypeError, ValueError) as e:
        raise WeightsError(f"{path}: bad model_config ({e})") from None
    model = TaskNet(cfg)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise WeightsError(f"{path}: weights do not fit the TaskNet config ({str(e)[:300]})") from None
    model.eval()
    if "model_version" not in meta:
        meta["model_version"] = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    meta.setdefault("model_id", "tasknet")
    return model, meta
