"""Wall time of the full default campaign: `rover campaign paper` (27 trials).

    python bench/campaign.py [--out DIR] [--jobs N] [--protocol entrapment] [--trials N]

Runs the paper's protocol (3 speeds x 3 modes x 3 trials, lockstep, through the real
services: one lane of services per job, up across its trials) and writes
bench/results/campaign.json with wall_s, cpu_s (user + system CPU seconds of the campaign
and every process it started), the load average before and after, the trial count, jobs and
the per-trial wall times. ``--protocol entrapment``: `rover campaign entrapment` (its three
scenarios x three controllers x --trials, default 3) instead, into
bench/results/campaign-entrapment.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="keep the campaign here (default: a temporary directory)")
    parser.add_argument("--jobs", type=int, help="trials at once (default: the campaign's default)")
    parser.add_argument("--protocol", choices=["paper", "entrapment"], default="paper")
    parser.add_argument("--trials", type=int, help="trials per cell (default: the campaign's, 3)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "campaign"
        command = [sys.executable, "-m", "services.cli", "campaign", args.protocol, "--out", str(out)]
        for option, value in (("--jobs", args.jobs), ("--trials", args.trials)):
            if value:
                command += [option, str(value)]
        load_before = os.getloadavg()
        start = time.monotonic()
        subprocess.run(command, check=True, cwd=ROOT)
        wall_s = time.monotonic() - start
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        manifest = json.loads((out / "campaign.json").read_text())
    trials = manifest["trials"]
    result = {"wall_s": wall_s, "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
              "loadavg_before": [round(x, 2) for x in load_before],
              "loadavg_after": [round(x, 2) for x in os.getloadavg()], "cores": os.cpu_count(),
              "trials": len(trials), "ok": sum(t["ok"] for t in trials),
              "jobs": manifest["jobs"], "trial_wall_s": {t["rover_id"]: round(t["wall_s"], 2) for t in trials}}
    result["protocol"] = args.protocol
    name = "campaign.json" if args.protocol == "paper" else f"campaign-{args.protocol}.json"
    path = ROOT / "bench" / "results" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{args.protocol} campaign: {result['ok']}/{result['trials']} trials in {wall_s:.1f} s "
          f"({result['cpu_s']} s of CPU) with {result['jobs']} jobs (target <= 30 s), load "
          f"{result['loadavg_before'][0]} -> {result['loadavg_after'][0]} -> {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
