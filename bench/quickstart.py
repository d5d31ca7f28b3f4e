"""The README's first command on a fresh clone: a clean clone of this repository, a new virtual
environment, then the quickstart's first line exactly as the README writes it, timed part by part
(install, render, map), with the disk it leaves. Issue 38's goal: rc 0 within 3 minutes on 2 cores,
no system ffmpeg.

    python -m bench.quickstart          # writes bench/results/quickstart.md

Run it with no other work on the machine: it is a wall-clock measurement.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import write_section

ROOT = Path(__file__).resolve().parents[1]


def first_command(readme: Path) -> str:
    """The first line of the README's quickstart code block."""
    block = re.search(r"## Quickstart\s+```bash\n(.*?)```", readme.read_text(), re.S)
    if not block:
        raise SystemExit("README.md has no quickstart block")
    return block.group(1).strip().splitlines()[0]


def _du_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    command = first_command(ROOT / "README.md")
    parts = [p.strip() for p in command.split("&&")]
    with tempfile.TemporaryDirectory() as tmp:
        clone, venv = Path(tmp) / "reeffield", Path(tmp) / "venv"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        env_path = f"{venv / 'bin'}:/usr/bin:/bin"
        times, rc = [], 0
        for part in parts:
            t = time.perf_counter()
            rc = subprocess.run(["bash", "-c", part], cwd=clone, env={"PATH": env_path, "HOME": tmp,
                                                                       "PIP_NO_CACHE_DIR": "1"},
                                capture_output=True).returncode
            times.append(time.perf_counter() - t)
            if rc:
                break
        venv_mb, demo_mb = _du_mb(venv), _du_mb(clone / "demo") if (clone / "demo").exists() else 0.0
    ffmpeg = shutil.which("ffmpeg")
    lines = ["| part | seconds |", "|---|---|"]
    lines += [f"| `{p}` | {s:.1f} |" for p, s in zip(parts, times)]
    lines.append(f"| **total** | **{sum(times):.1f}** ({sum(times) / 60:.1f} min) |")
    body = (f"A clean clone and a new virtual environment (pip's cache off, HOME empty: no numba cache), then "
            f"the README's first command part by part; exit status {rc}; system ffmpeg "
            f"{'present at ' + ffmpeg if ffmpeg else 'absent'}. Disk: {venv_mb:.0f} MB environment + {demo_mb:.0f} MB "
            f"demo outputs. Goal (issue 38): rc 0 within 3 minutes on 2 cores.\n\n" + "\n".join(lines))
    write_section("quickstart", "The README's first command on a fresh clone", "python -m bench.quickstart", body)


if __name__ == "__main__":
    main()
