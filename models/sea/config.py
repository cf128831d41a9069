"""Model/training configuration: one YAML file per variant (`models/configs/*.yaml`)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class Config(SimpleNamespace):
    """A nested namespace over the YAML; `raw` keeps the plain dict for the manifest."""


def _ns(value):
    if isinstance(value, dict) and not any(k in value for k in ("timm_name", "vision_width", "open_clip_name")):
        return Config(**{k: _ns(v) for k, v in value.items()})
    return value


def load_config(name_or_path: str, overrides: dict | None = None) -> Config:
    """Loads `configs/<name>.yaml` (or a path), applying dotted `overrides` ("train.epochs": 1)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.yaml"
    raw = yaml.safe_load(path.read_text())
    for key, value in (overrides or {}).items():
        node = raw
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    cfg = _ns(raw)
    cfg.raw = raw
    return cfg
