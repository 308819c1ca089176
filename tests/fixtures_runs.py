"""Oracle runs of synthetic surveys through the CLI, as a lab would make them before `reeflift compare`."""
from __future__ import annotations

from pathlib import Path

from reeflift.cli import main as cli


def oracle_run(survey: Path, out: Path) -> Path:
    """`reeflift synth detections --profile oracle` then `reeflift run --method consensus` into `out` (in this
    process: the runs are the fixtures, not the command's process, which costs ~2 s of imports a start)."""
    dets = survey / "dets.json"
    for argv in (["synth", "detections", str(survey), "--profile", "oracle", "--out", str(dets)],
                 ["run", str(survey), "--detections", str(dets), "--method", "consensus", "--tau-merge", "0.8",
                  "--out", str(out)]):
        code = cli(argv)
        if code != 0:
            raise RuntimeError(f"reeflift {' '.join(argv)} exited {code}")
    return out
