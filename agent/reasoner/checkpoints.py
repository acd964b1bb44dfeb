"""Resolving `policy.model`: a checkpoint directory, or `twin` / `tiny`.

    <dir>   a local HF-layout directory (twin layout or OpenVLA/ECoT layout)
    twin    the shipped twin policy: $ECOT_TWIN_CHECKPOINT, else agent/reasoner/checkpoints/twin-v4;
            until a trained one is shipped, falls back to `tiny` (with a warning)
    tiny    a random twin-layout checkpoint, generated once into <cache_dir>/tiny-twin
            (`tiny-openvla`: the OpenVLA layout, into <cache_dir>/tiny-openvla)
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger("ecot.reasoner")

SHIPPED_TWIN = Path(__file__).parent / "checkpoints" / "twin-v4"
TINY_LAYOUTS: dict[str, str] = {"tiny": "twin", "tiny-twin": "twin", "tiny-openvla": "openvla"}
TINY_VERSION = "v2"  # bump when make_tiny changes what it writes


def default_cache_dir() -> Path:
    return Path(os.environ.get("ECOT_CACHE_DIR", Path.home() / ".cache" / "ecot-agent"))


def tiny_checkpoint(layout: str = "twin", cache_dir: str | Path | None = None) -> Path:
    """The tiny random checkpoint of `layout`, generated on first use."""
    from .make_tiny import LAYOUTS
    out = Path(cache_dir or default_cache_dir()) / f"tiny-{layout}-{TINY_VERSION}"
    if not (out / "config.json").is_file():
        tmp = out.with_name(out.name + f".tmp{os.getpid()}")
        LAYOUTS[layout](tmp)
        try:
            tmp.rename(out)
        except OSError:  # another process made it first
            pass
        log.info("generated the tiny %s checkpoint in %s", layout, out)
    return out


def shipped_twin() -> Path:
    """Where `twin` points: $ECOT_TWIN_CHECKPOINT, else the shipped twin-v4."""
    return Path(os.environ.get("ECOT_TWIN_CHECKPOINT", SHIPPED_TWIN))


def resolve_model(model: str, cache_dir: str | Path | None = None) -> Path:
    if model in TINY_LAYOUTS:
        return tiny_checkpoint(TINY_LAYOUTS[model], cache_dir)
    if model == "twin":
        shipped = shipped_twin()
        if (shipped / "config.json").is_file():
            return shipped
        log.warning("no trained twin checkpoint at %s yet: using the random `tiny` one", shipped)
        return tiny_checkpoint("twin", cache_dir)
    path = Path(model).expanduser()
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"policy.model {model!r}: no checkpoint directory there (needs "
                                "config.json); use a local HF-layout directory, `twin` or `tiny`")
    return path
