"""A twin checkpoint's optional parts beside its weights (the layout heads, the relation head):
each one safetensors file and one entry of config.json naming it."""

from __future__ import annotations

import json
from pathlib import Path


def save_part(ckpt_dir: str | Path, file: str, module, key: str, entry: dict) -> None:
    """Writes `module`'s weights (float32) to `file` in the checkpoint and `entry` as
    config.json's `key`."""
    from safetensors.torch import save_file
    d = Path(ckpt_dir)
    save_file({k: v.detach().contiguous().float() for k, v in module.state_dict().items()},
              str(d / file))
    meta = json.loads((d / "config.json").read_text())
    meta[key] = entry
    (d / "config.json").write_text(json.dumps(meta, indent=2))


def load_part(ckpt_dir: str | Path, file: str, key: str) -> tuple[dict, dict] | None:
    """(config.json's `key` entry, the weights in `file`), or None where the checkpoint has no
    such entry; a ValueError where it names the part but the file is missing."""
    from safetensors.torch import load_file
    d = Path(ckpt_dir)
    entry = json.loads((d / "config.json").read_text()).get(key)
    if entry is None:
        return None
    if not (d / file).is_file():
        raise ValueError(f"{d}: config.json names {key!r}, but {file} is missing")
    return entry, load_file(str(d / file))
