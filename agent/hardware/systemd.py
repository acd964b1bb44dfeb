"""Rendering and installing the systemd units of `configs/systemd/` (`@NAME@` placeholders).

`render_units(...)` returns {file name: text}; `install_units(units, dest)` writes them. Nothing
here runs systemctl: the command prints the next steps instead.
"""

from __future__ import annotations

import getpass
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = ROOT / "configs" / "systemd"
SYSTEM_DIR = Path("/etc/systemd/system")


def user_dir() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "systemd" / "user"


@dataclass(frozen=True)
class UnitParams:
    config: str  # absolute path of the run config
    python: str = sys.executable
    workdir: str = str(ROOT)
    user: str = ""  # system units: the account the agent runs as
    zenoh_config: str = ""  # the router's JSON5; "" = no router unit


def _fill(text: str, p: UnitParams) -> str:
    values = {"@PYTHON@": p.python, "@CONFIG@": p.config, "@WORKDIR@": p.workdir,
              "@USER@": p.user or getpass.getuser(), "@ZENOH_CONFIG@": p.zenoh_config}
    for key, value in values.items():
        text = text.replace(key, value)
    left = sorted(set(re.findall(r"@[A-Z_]+@", text)))
    if left:
        raise ValueError(f"unfilled unit placeholders {left}")
    return text


def render_units(params: UnitParams, user: bool = False) -> dict[str, str]:
    """The unit files for `params`: the agent (system or user variant) and, with a zenoh
    config, the router."""
    if not TEMPLATES.is_dir():
        raise FileNotFoundError(f"{TEMPLATES}: the unit templates are missing (run from a "
                                "checkout of the project)")
    agent = "ecot-agent.user.service" if user else "ecot-agent.service"
    units = {"ecot-agent.service": _fill((TEMPLATES / agent).read_text(), params)}
    if params.zenoh_config:
        units["ecot-zenoh-router.service"] = _fill(
            (TEMPLATES / "ecot-zenoh-router.service").read_text(), params)
    return units


def install_units(units: dict[str, str], dest: Path) -> list[Path]:
    dest.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in units.items():
        path = dest / name
        path.write_text(text)
        path.chmod(0o644)
        written.append(path)
    return written


def next_steps(user: bool, units: dict[str, str]) -> str:
    ctl = "systemctl --user" if user else "sudo systemctl"
    names = " ".join(sorted(units, reverse=True))
    lines = [f"{ctl} daemon-reload", f"{ctl} enable --now {names}",
             f"{'journalctl --user' if user else 'journalctl'} -u ecot-agent -f"]
    if user:
        lines.insert(0, "loginctl enable-linger $USER   # run without a login session")
    return "\n".join(lines)
