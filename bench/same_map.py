"""Is the map the same? Digests of every output of one `reeffield map` run on a small synthetic
dive, to compare before and after a change that must not change results (a refactor).

    python -m bench.same_map --save before.json          # on the old code
    python -m bench.same_map --compare before.json       # on the new code: exit 1 if anything differs

The cloud, trajectory, cover table and ortho map are compared byte for byte; the run record with
its wall-clock fields (timings, memory, real-time factor, wall time) taken out; the report with its
wall-time line taken out. The dive is rendered once into ``--work`` (default data/same_map).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path

CLOCK_KEYS = ("timings_s", "worker_s", "wall_s", "cpu_s", "realtime_factor", "memory_mb")


def comparable_outputs(folder: Path, relocated: bool = False) -> dict[str, bytes]:
    """Every output of a map in ``folder`` (reef.*, files), as bytes, with what differs between two
    runs of the same map taken out: the run record's wall-clock fields and the report's wall-time
    line. ``relocated``: two maps in different folders (of the same videos, perhaps from other
    paths) — the folder's own path (written by the TagLab project) and the inputs' folders go too."""
    out = {}
    for path in sorted(folder.glob("reef.*")):
        if path.is_dir():
            continue
        data = path.read_bytes()
        if path.name.endswith(".run.json"):
            record = json.loads(data)
            for k in CLOCK_KEYS:
                record.pop(k, None)
            if relocated:
                record["inputs"] = [Path(i).name for i in record["inputs"]]
            data = json.dumps(record, sort_keys=True).encode()
        elif path.name.endswith(".report.html"):
            data = re.sub(rb"<tr><th>wall time</th><td>[^<]*</td></tr>", b"", data)
        if relocated:
            data = data.replace(str(folder.resolve()).encode(), b"OUT").replace(str(folder).encode(), b"OUT")
        out[path.name] = data
    return out


def digests(folder: Path) -> dict[str, str]:
    """sha256 of each output in ``folder`` (:func:`comparable_outputs`)."""
    return {name: hashlib.sha256(data).hexdigest() for name, data in comparable_outputs(folder).items()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("data/same_map"))
    ap.add_argument("--save", type=Path, help="write the digests here")
    ap.add_argument("--compare", type=Path, help="compare with digests saved earlier")
    args = ap.parse_args(argv)
    from reeffield.cli import app

    dive = args.work / "dive"
    if not (dive / "dive.mp4").exists():
        app(["synth", "--out", str(dive), "--seed", "5", "--size", "480x270", "--duration", "4", "--force"],
            standalone_mode=False)
    out = args.work / "map"
    app(["map", str(dive / "dive.mp4"), "--out", str(out / "reef.ply"), "--force", "--threads", "2"],
        standalone_mode=False)
    now = digests(out)
    if args.save:
        args.save.write_text(json.dumps(now, indent=2) + "\n")
        print(f"wrote {args.save}: {len(now)} outputs")
    if args.compare:
        before = json.loads(args.compare.read_text())
        differ = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        for k in differ:
            print(f"differs: {k}")
        print("the same map" if not differ else f"{len(differ)} of {len(now)} outputs differ")
        sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
