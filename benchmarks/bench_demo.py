"""``make demo`` end to end from empty data and output folders, with the time of each of its
stages (taken from the commands make echoes) and their shares of the total.

    python benchmarks/bench_demo.py [--work DIR] [--out results.json]

The recordings and cache it leaves in ``--work``/data are what the other benchmarks read.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGE = re.compile(r"^\S*python\S* -m (fillsense\.\w+)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--work", type=Path, default=REPO / "outputs" / "bench" / "demo")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "demo.json")
    args = ap.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    cmd = [
        "make",
        "--no-print-directory",
        "demo",
        f"DATA={args.work / 'data'}",
        f"OUTPUTS={args.work / 'outputs'}",
    ]
    stages: list[list] = []
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
    )
    tail: list[str] = []
    for line in proc.stdout:
        now = time.perf_counter() - t0
        tail = [*tail[-40:], line]
        # make echoes each command before it runs it: a stage starts there
        if m := STAGE.match(line):
            if stages:
                stages[-1][2] = now
            stages.append([m[1], now, None])
    total = time.perf_counter() - t0
    if proc.wait() != 0:
        sys.exit("bench_demo: make demo failed:\n" + "".join(tail))
    stages[-1][2] = total
    res = {
        "total_s": total,
        "stages": [{"stage": s, "seconds": b - a, "share": (b - a) / total} for s, a, b in stages],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"{'make demo, from empty folders':<52}{'seconds':>10}{'share':>10}")
    for s in res["stages"]:
        print(f"{'  ' + s['stage']:<52}{s['seconds']:>10.0f}{s['share']:>10.0%}")
    print(f"{'  total (set-up check included)':<52}{total:>10.0f}{1:>10.0%}")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
