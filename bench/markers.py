"""Markers and scale bars of synthetic surveys: triangulation, scale, and registration by markers.

    .venv/bin/python bench/markers.py [--seeds 0] [--markers 8] [--sfm ideal] [--root var/markers] [--out bench/out]

For each seed S: `reeflift synth --preset tiny --sfm SFM --seed S --rolling-shutter --markers N --no-images` and its
evolution (`reeflift synth evolve --years 1 --seed S+1`), then
1. the markers triangulated by the reader (`read_metashape_xml`, through `Camera.pixel_rays`) from their
   pinned projections: reprojection RMS (px, pooled over every projection used) with the rolling shutter
   modelled and with it ignored (the cameras' motion dropped), and the 3D error against truth/markers.json;
2. the scale bars: length x the reported metres_per_unit vs the true length, as written (chunk transform:
   metres) and with the chunk transform removed (an unscaled chunk: metres_per_unit from the bars, vs the
   chunk's true scale; the evolved survey's bars measure its misregistration's 1 % scale; under
   `--sfm realistic` they measure the plot's scale error too, recorded as `plot_scales`);
3. `reeflift compare` of the two surveys' runs (oracle detections, `run --method consensus`) with
   `--registration icp`, `markers` (markers, then ICP) and `markers --no-refine`: report.json's registration
   error against the true misregistration (mm RMS over the first survey's vertices).
Surveys and runs are cached under --root; writes OUT/markers_bench.json.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.io.metashape import parse_metashape_xml  # noqa: E402
from core.markers import triangulate_markers  # noqa: E402

REGISTRATIONS = {"icp": ["--registration", "icp"], "markers+icp": ["--registration", "markers"],
                 "markers": ["--registration", "markers", "--no-refine"]}


def _run(cmd: list[str]) -> str:
    r = subprocess.run([sys.executable, "-m", "reeflift", *cmd], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"reeflift {' '.join(cmd)} failed: {r.stderr.strip()[-600:]}")
    return r.stdout


def pooled_rms(markers) -> tuple[float, int]:
    """(RMS px over every projection used, number of projections) of triangulated markers."""
    used = [m for m in markers.values() if m.position is not None and m.used >= 2]
    n = sum(m.used for m in used)
    return float(np.sqrt(sum(m.rms_px ** 2 * m.used for m in used) / max(n, 1))), n


def triangulation(survey: Path) -> dict:
    """Reprojection RMS with and without the rolling shutter, 3D error vs truth (survey-frame mm)."""
    cs = parse_metashape_xml((survey / "cameras.xml").read_bytes(), str(survey / "cameras.xml"))
    truth = {m["label"]: np.array(m["survey"]) for m in json.loads((survey / "truth" / "markers.json").read_text())["markers"]}
    out = {}
    for name, cams in (("rolling_shutter", dict(cs.items())),
                       ("ignored", {k: replace(c, rolling_shutter=None) for k, c in cs.items()})):
        markers = {k: replace(m, position=None, rms_px=None, used=0) for k, m in cs.markers.items()}
        triangulate_markers(markers, cams)
        rms, n = pooled_rms(markers)
        err = [1000 * float(np.linalg.norm(m.position - truth[m.label])) for m in markers.values() if m.position is not None]
        out[name] = {"rms_px": rms, "n_projections": n, "n_triangulated": len(err),
                     "error_rms_mm": float(np.sqrt(np.mean(np.square(err)))), "error_max_mm": max(err)}
    out["n_markers"] = len(cs.markers)
    return out


def scale_bars(survey: Path) -> dict:
    """Bars' lengths with the reported metres_per_unit vs truth: as written, and with no chunk transform."""
    text = (survey / "cameras.xml").read_text()
    unscaled = re.sub(r"\n\s*<transform>\s*<rotation locked.*?</transform>", "", text, flags=re.S)
    assert unscaled != text, "chunk transform not found"
    chunk_scale = float(np.cbrt(np.linalg.det(np.array(
        json.loads((survey / "truth" / "synth.json").read_text())["chunk_transform"])[:3, :3])))
    synth = json.loads((survey / "truth" / "synth.json").read_text())
    mis = survey / "truth" / "misregistration.json"
    plot_scales = (json.loads(mis.read_text())["plot_scales"] if mis.exists() else synth["stats"]["sfm"]["plot_scales"])
    out = {"chunk_scale_true": chunk_scale, "plot_scales": plot_scales}
    for name, xml in (("as_written", text), ("unscaled_chunk", unscaled)):
        cs = parse_metashape_xml(xml.encode(), f"{survey}/cameras.xml ({name})")
        bars = [{"label": b.label, "true_m": b.distance, "measured_m": b.length * cs.metres_per_unit,
                 "error_pct": 100 * (b.length * cs.metres_per_unit / b.distance - 1)}
                for b in cs.scale_bars if b.length is not None]
        out[name] = {"metres_per_unit": cs.metres_per_unit, "source": cs.metres_per_unit_source,
                     "warnings": cs.warnings, "bars": bars, "max_abs_error_pct": max(abs(b["error_pct"]) for b in bars)}
    return out


def registration(root: Path, a: Path, b: Path, seed: int) -> dict:
    runs = []
    for s in (a, b):
        dets, run = s / "oracle.json", root / f"run_{s.name}"
        if not dets.exists():
            _run(["synth", "detections", str(s), "--profile", "oracle", "--seed", str(seed), "--out", str(dets)])
        if not (run / "colonies.json").exists():
            _run(["run", str(s), "--detections", str(dets), "--method", "consensus", "--tau-merge", "0.8",
                  "--out", str(run)])
        runs.append(run)
    out = {}
    for name, extra in REGISTRATIONS.items():
        cmp_dir = root / f"cmp_{b.name}_{name.replace('+', '_')}"
        _run(["compare", str(runs[0]), str(runs[1]), "--out", str(cmp_dir), *extra])
        rep = json.loads((cmp_dir / "report.json").read_text())
        reg = json.loads((cmp_dir / "changes.json").read_text())["pairs"][0]["registration"]
        out[name] = {"method": reg["method"], "error_rms_mm": 1000 * rep["registration_error_rms_m"],
                     "error_max_mm": 1000 * rep["registration_error_max_m"],
                     "before_rms_mm": 1000 * rep["misregistration_before_rms_m"],
                     "substrate_residual_rms_mm": 1000 * reg["residual_rms"],
                     "marker_rms_mm": 1000 * reg["markers"]["rms"] if "markers" in reg else None,
                     "n_shared_markers": reg["markers"]["n_used"] if "markers" in reg else None,
                     "precision": rep["transition_precision"], "recall": rep["transition_recall"]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--markers", type=int, default=8)
    ap.add_argument("--sfm", choices=["ideal", "realistic"], default="ideal")
    ap.add_argument("--root", default=str(ROOT / "var" / "markers"))
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    args = ap.parse_args(argv)
    root, out = Path(args.root), Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        a = root / f"tiny_rs_m{args.markers}_s{seed}" if args.sfm == "ideal" else \
            root / f"tiny_{args.sfm}_rs_m{args.markers}_s{seed}"
        b = root / f"{a.name}_e{seed + 1}"
        if not (a / "truth" / "markers.json").exists():
            _run(["synth", "--preset", "tiny", "--sfm", args.sfm, "--seed", str(seed), "--rolling-shutter", "--markers", str(args.markers),
                  "--no-images", "--quiet", "--out", str(a)])
        if not (b / "truth" / "markers.json").exists():
            _run(["synth", "evolve", str(a), "--years", "1", "--seed", str(seed + 1), "--out", str(b)])
        row = {"seed": seed, "sfm": args.sfm, "markers": args.markers, "triangulation": {s.name: triangulation(s) for s in (a, b)},
               "scale_bars": {s.name: scale_bars(s) for s in (a, b)}, "registration": registration(root, a, b, seed)}
        rows.append(row)
        for s in (a, b):
            t = row["triangulation"][s.name]
            print(f"{s.name}: {t['rolling_shutter']['n_triangulated']}/{t['n_markers']} markers triangulated; "
                  f"reprojection {t['rolling_shutter']['rms_px']:.3f} px RMS with the rolling shutter, "
                  f"{t['ignored']['rms_px']:.3f} px ignoring it ({t['rolling_shutter']['n_projections']} projections); "
                  f"3D error {t['rolling_shutter']['error_rms_mm']:.2f} mm RMS vs {t['ignored']['error_rms_mm']:.2f} mm")
        for survey, bars in row["scale_bars"].items():
            for name, sb in bars.items():
                if name in ("chunk_scale_true", "plot_scales"):
                    continue
                print(f"  {survey} scale bars, {name}: metres_per_unit {sb['metres_per_unit']:.6g} ({sb['source']}); "
                      + ", ".join(f"{b['label']} {b['measured_m']:.4f} m vs {b['true_m']:.4f} ({b['error_pct']:+.3f} %)"
                                  for b in sb["bars"]))
            print(f"  {survey} true chunk scale {bars['chunk_scale_true']:.6g}, plot scales "
                  + ", ".join(f"{v:.5f}" for v in bars["plot_scales"]))
        for name, r in row["registration"].items():
            print(f"  compare --registration {name}: error {r['error_rms_mm']:.2f} mm RMS (max {r['error_max_mm']:.2f}; "
                  f"{r['before_rms_mm']:.0f} mm before), substrate residual {r['substrate_residual_rms_mm']:.2f} mm"
                  + (f", marker residual {r['marker_rms_mm']:.2f} mm over {r['n_shared_markers']}"
                     if r["marker_rms_mm"] is not None else "")
                  + f"; precision {r['precision']:.3f} recall {r['recall']:.3f}")
    dest = out / ("markers_bench.json" if args.sfm == "ideal" else f"markers_bench_{args.sfm}.json")
    dest.write_text(json.dumps(rows, indent=1))
    print(f"-> {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
