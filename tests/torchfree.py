"""A check the robot-side modules' tests share: importing them loads no torch."""

import subprocess
import sys


def torch_free_error(*modules: str) -> str:
    """Why importing `modules` in a fresh interpreter loads torch (or fails), or "" if it does
    not."""
    code = (f"import sys, {', '.join(modules)}; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return "" if done.returncode == 0 else done.stderr[-500:]
