"""Oracle runs of synthetic surveys through the CLI, as a lab would make them before `reeflift compare`."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

PY = [sys.executable, "-m", "reeflift"]


def oracle_run(survey: Path, out: Path) -> Path:
    """`reeflift synth detections --profile oracle` then `reeflift run --method consensus` into `out`."""
    dets = survey / "dets.json"
    subprocess.run(PY + ["synth", "detections", str(survey), "--profile", "oracle", "--out", str(dets)], check=True,
                   capture_output=True)
    subprocess.run(PY + ["run", str(survey), "--detections", str(dets), "--method", "consensus", "--tau-merge", "0.8",
                         "--out", str(out)], check=True, capture_output=True)
    return out
