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


def digests(folder: Path) -> dict[str, str]:
    """sha256 of each output in ``folder`` (reef.*), wall-clock fields removed where they live."""
    out = {}
    for path in sorted(folder.glob("reef.*")):
        data = path.read_bytes()
        if path.name.endswith(".run.json"):
            record = json.loads(data)
            for k in CLOCK_KEYS:
                record.pop(k, None)
            data = json.dumps(record, sort_keys=True).encode()
        elif path.name.endswith(".report.html"):
            data = re.sub(rb"<tr><th>wall time</th><td>[^<]*</td></tr>", b"", data)
        out[path.name] = hashlib.sha256(data).hexdigest()
    return out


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
