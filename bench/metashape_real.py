"""What reeflift makes of real Metashape files: per file, the version, sensors, cameras, rolling shutter,
markers and scale bars, and the accuracy checks that need no images.

    .venv/bin/python bench/metashape_real.py FILE [FILE ...]      (cameras XML, .psx or .psz)

Per file it prints:
- the document version, each sensor's type and camera count, cameras aligned / unaligned / disabled;
- rolling shutter: sensors that declare it, cameras with a `<rolling_shutter>` block, the largest motion;
- markers with projections (pinned / not), and the RMS reprojection (px) of markers triangulated through
  `Camera.pixel_rays` from Metashape's own projections, three ways: as read, without the rolling shutter
  (when there is one), and with Metashape's P1/P2 taken the other way round (the 1.4+ swap check);
- each scale bar's measured length (world units and metres through the reported `metres_per_unit`) next to
  its reference distance, and the reader's warnings; a file the reader refuses prints its error.

Third-party files stay outside the repository (var/ is gitignored). No tuning happens here: the figures
are the reader's, on data it has never seen.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.cameras import Camera, CameraSet  # noqa: E402
from core.errors import InputError  # noqa: E402
from core.io.cameras import load_cameras  # noqa: E402
from core.markers import scale_from_bars, triangulate_markers  # noqa: E402


def _document_version(path: Path) -> str:
    """The `<document version>` of an XML export (projects: the reader's format_version)."""
    if path.suffix.lower() != ".xml":
        return ""
    import xml.etree.ElementTree as ET
    try:
        for _, el in ET.iterparse(path, events=("start",)):
            return f"<{el.tag}> version {el.get('version')}"
    except ET.ParseError as exc:
        return f"not XML ({exc})"
    return ""


def _without_rolling_shutter(cams: dict[str, Camera]) -> dict[str, Camera]:
    return {k: dataclasses.replace(c, rolling_shutter=None) for k, c in cams.items()}


def _p_swapped(cams: dict[str, Camera]) -> dict[str, Camera]:
    """The same cameras with the tangential terms p1 <-> p2 exchanged (the other reading of 1.4+ files)."""
    out = {}
    for k, c in cams.items():
        d = c.intrinsics.distortion
        intr = dataclasses.replace(c.intrinsics, distortion=dataclasses.replace(d, p1=d.p2, p2=d.p1))
        out[k] = dataclasses.replace(c, intrinsics=intr)
    return out


def _marker_rms(cs: CameraSet, cams: dict[str, Camera]) -> tuple[float | None, int, int, list]:
    """Triangulate copies of the file's markers with `cams` -> (pooled RMS px, markers, projections, markers)."""
    markers = {i: dataclasses.replace(m, position=None, rms_px=None, used=0) for i, m in cs.markers.items()}
    triangulate_markers(markers, cams)
    done = [m for m in markers.values() if m.position is not None]
    if not done:
        return None, 0, 0, list(markers.values())
    sq = sum(m.rms_px ** 2 * m.used for m in done)
    n = sum(m.used for m in done)
    return float(np.sqrt(sq / n)), len(done), n, list(markers.values())


def _rs_summary(cs: CameraSet) -> str:
    rs_sensors = [f"{k}" for k, s in cs.sensors.items() if s.get("rolling_shutter")]
    cams = [c for c in cs.values() if c.rolling_shutter is not None]
    if not cams and not rs_sensors:
        return "none (no sensor declares it, no camera carries <rolling_shutter>)"
    moves = [float(np.linalg.norm(c.rolling_shutter.translation)) for c in cams]
    angles = [float(np.degrees(np.arccos(np.clip((np.trace(c.rolling_shutter.rotation) - 1) / 2, -1, 1))))
              for c in cams] if cams and hasattr(cams[0].rolling_shutter, "rotation") else []
    line = f"sensors {rs_sensors or 'none'}; {len(cams)} camera(s) with a block"
    if moves:
        line += f"; |t_rs| median {np.median(moves):.4g}, max {max(moves):.4g} world units"
    if angles:
        line += f"; rotation median {np.median(angles):.4g} deg, max {max(angles):.4g} deg"
    return line


def report(path: Path) -> None:
    print(f"=== {path}")
    version = _document_version(path)
    if version:
        print(f"document: {version}")
    try:
        cs = load_cameras(path)
    except InputError as exc:
        print(f"reader:   refused: {exc}")
        return
    print(f"format:   {cs.format} {cs.format_version}")
    counts: dict[str, int] = {}
    for c in cs.values():
        counts[c.sensor] = counts.get(c.sensor, 0) + 1
    types: dict[str, int] = {}
    for sid, s in cs.sensors.items():
        kind = s.get("type") or s.get("projection") or "?"
        types[kind] = types.get(kind, 0) + 1
    print(f"sensors:  {len(cs.sensors)} ({', '.join(f'{k}: {v}' for k, v in sorted(types.items()))})")
    total = len(cs) + len(cs.unaligned) + len(cs.disabled)
    print(f"cameras:  {len(cs)} aligned of {total} ({len(cs.unaligned)} unaligned, {len(cs.disabled)} disabled)")
    print(f"rolling shutter: {_rs_summary(cs)}")
    mpu = cs.metres_per_unit
    print(f"scale:    metres_per_unit {mpu if mpu is None else f'{mpu:.9g}'} [{cs.metres_per_unit_source}]")
    if cs.crs:
        print(f"crs:      {cs.crs[:90]}{'...' if len(cs.crs) > 90 else ''}")
    n_proj = sum(len(m.projections) for m in cs.markers.values())
    n_pin = sum(p.pinned for m in cs.markers.values() for p in m.projections)
    seen = sum(bool(m.projections) for m in cs.markers.values())
    print(f"markers:  {len(cs.markers)} ({seen} with projections; {n_proj} projections, {n_pin} pinned)")
    cams = dict(cs)
    if cs.markers:
        rms, n_m, n_p, tri = _marker_rms(cs, cams)
        if rms is None:
            print("marker RMS: none triangulated (fewer than two projections in aligned cameras)")
        else:
            print(f"marker RMS as read: {rms:.3f} px ({n_m} markers, {n_p} projections)")
            if any(c.rolling_shutter is not None for c in cams.values()):
                r2, *_ = _marker_rms(cs, _without_rolling_shutter(cams))
                print(f"marker RMS without rolling shutter: {r2:.3f} px")
            if any(c.intrinsics.distortion.p1 or c.intrinsics.distortion.p2 for c in cams.values()):
                r3, *_ = _marker_rms(cs, _p_swapped(cams))
                print(f"marker RMS with p1/p2 the other way: {r3:.3f} px")
            worst = sorted((m for m in tri if m.rms_px is not None), key=lambda m: -m.rms_px)[:3]
            print("worst markers: " + ", ".join(f"{m.label} {m.rms_px:.2f} px ({m.used} views)" for m in worst))
    if cs.scale_bars:
        centres = {k: c.center for k, c in cams.items()}
        bars = [dataclasses.replace(b, length=None, problem="") for b in cs.scale_bars]
        est, src, warns = scale_from_bars(bars, cs.markers, centres)
        print(f"scale bars: {len(bars)}; from the bars alone {est if est is None else f'{est:.9g}'} m/unit"
              f" [{src}]")
        for b in bars:
            if b.length is None:
                print(f"  {b.label}: not measured ({b.problem})")
                continue
            line = f"  {b.label}: {b.length:.6g} units"
            if mpu is not None:
                line += f" = {b.length * mpu:.6g} m"
                if b.distance:
                    line += f" vs reference {b.distance:.6g} m ({100 * (b.length * mpu / b.distance - 1):+.3f} %)"
            elif b.distance:
                line += f", reference {b.distance:.6g} m (no metres_per_unit to compare)"
            print(line + (f" [{b.problem}]" if b.problem else ""))
        for w in warns:
            print(f"  warning: {w}")
    for w in cs.warnings:
        print(f"warning:  {w}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", type=Path)
    args = ap.parse_args(argv)
    for f in args.files:
        report(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
