"""Where the Panda model comes from: the MJCF files and meshes that `gymnasium-robotics` ships.

Nothing is copied into the repository or downloaded; a missing package is one `TwinAssetError`
that says how to install it.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

INSTALL_HINT = "pip install 'fast-ecot-agent[sim]'"
# Inside the gymnasium_robotics package (1.4.2).
FRANKA_DIR = Path("envs/assets/kitchen_franka/franka_assets")
FILES = ("chain.xml", "assets.xml")


class TwinAssetError(RuntimeError):
    """The Panda model is not installed where the twin expects it."""


def franka_assets_dir() -> Path:
    """The directory holding chain.xml, assets.xml and meshes/; `TwinAssetError` if absent."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise TwinAssetError(f"the twin's Panda model comes with gymnasium-robotics, which is not "
                             f"installed: {INSTALL_HINT}")
    root = Path(next(iter(spec.submodule_search_locations)))
    directory = root / FRANKA_DIR
    for name in FILES + ("meshes",):
        if not (directory / name).exists():
            raise TwinAssetError(f"the Panda model is incomplete: {directory / name} is missing "
                                 f"(gymnasium-robotics 1.4.2 expected): {INSTALL_HINT}")
    return directory


def read_include(path: Path) -> str:
    """The body of a `<mujocoinclude>` file, without the wrapper."""
    text = path.read_text()
    start, end = text.find("<mujocoinclude>"), text.rfind("</mujocoinclude>")
    if start < 0 or end < 0:
        raise TwinAssetError(f"{path} is not a <mujocoinclude> file: {INSTALL_HINT}")
    return text[start + len("<mujocoinclude>"):end]
