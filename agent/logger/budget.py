"""The disk budget: keep the MCAP files under some folders below a total size by deleting the
oldest first (by modification time), never the ones being written."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("ecot.logger")


@dataclass(frozen=True)
class Deleted:
    path: str
    bytes: int


def mcap_files(roots) -> list[Path]:
    seen, out = set(), []
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            continue
        for p in root.rglob("*.mcap"):
            rp = p.resolve()
            if rp not in seen and p.is_file():
                seen.add(rp)
                out.append(p)
    return out


def enforce(roots, budget_bytes: int, keep=()) -> list[Deleted]:
    """Deletes the oldest `*.mcap` under `roots` until their total is within `budget_bytes`."""
    if budget_bytes <= 0:
        return []
    keep = {Path(k).resolve() for k in keep}
    files = []
    for p in mcap_files(roots):
        try:
            st = p.stat()
        except FileNotFoundError:
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in files)
    deleted = []
    for _, size, path in sorted(files, key=lambda t: t[0]):
        if total <= budget_bytes:
            break
        if path.resolve() in keep:
            continue
        try:
            path.unlink()
        except OSError as e:
            log.warning("disk budget: cannot delete %s: %s", path, e)
            continue
        total -= size
        deleted.append(Deleted(str(path), size))
        log.warning("disk budget %.1f GiB: deleted the oldest recording %s (%.1f MiB)",
                    budget_bytes / (1 << 30), path, size / (1 << 20))
    return deleted
