"""`reeflift cameras info FILE [--json]`: what a camera file holds (format, sensors, camera counts)."""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import json
from collections import Counter

from core.cameras import CameraSet
from core.io.cameras import load_cameras
from core.units import scale_sentence

# Unaligned / disabled labels listed before "... and N more".
_MAX_LISTED = 20


def register(subparsers) -> None:
    group = subparsers.add_parser("cameras", help="inspect camera files (Metashape XML, COLMAP, reeflift JSON)")
    sub = group.add_subparsers(dest="cameras_command", metavar="SUBCOMMAND")
    info = sub.add_parser("info", help="format, sensors and camera counts of a camera file or COLMAP folder")
    info.add_argument("path", metavar="FILE", help="Metashape XML, COLMAP model folder or file, reeflift JSON")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.add_argument("--chunk", metavar="LABEL", help="chunk of a Metashape project (default: the active one)")
    info.add_argument("--frame", metavar="ID", type=int, default=None,
                      help="frame of a multi-frame chunk (its id; a chunk of several frames needs it)")
    info.set_defaults(func=_info)
    group.set_defaults(func=lambda args: (group.print_help(), 2)[1])


def summary(cs: CameraSet) -> dict:
    """CameraSet -> the JSON-ready summary `info` prints."""
    sizes = Counter(f"{c.width}x{c.height}" for c in cs.values())
    return {
        "source": cs.source,
        "format": getattr(cs, "format", "unknown"),
        "version": getattr(cs, "format_version", ""),
        **({"version_source": cs.version_source} if getattr(cs, "version_source", None) else {}),
        **({"chunk": cs.chunk_label, "frame": getattr(cs, "frame_id", None)} if cs.chunk_label is not None else {}),
        "sensors": list(cs.sensors.values()),
        "counts": {"aligned": len(cs), "unaligned": len(cs.unaligned), "disabled": len(cs.disabled)},
        "unaligned": list(cs.unaligned),
        "disabled": list(cs.disabled),
        "image_sizes": dict(sizes),
        "up": None if cs.up is None else [float(v) for v in cs.up],
        "metres_per_unit": cs.metres_per_unit,
        "metres_per_unit_source": cs.metres_per_unit_source,
        "markers": [{"id": m.id, "label": m.label, "projections": len(m.projections), "used": m.used,
                     "position": None if m.position is None else [float(v) for v in m.position],
                     "rms_px": m.rms_px,
                     "reference": None if m.reference is None else [float(v) for v in m.reference]}
                    for m in cs.markers.values()],
        "scale_bars": [{"id": b.id, "label": b.label, "reference_m": b.distance, "accuracy_m": b.accuracy,
                        "enabled": b.enabled, "length_model_units": b.length,
                        "length_m": (None if b.length is None or cs.metres_per_unit is None
                                     else b.length * cs.metres_per_unit), "problem": b.problem}
                       for b in cs.scale_bars],
        "warnings": list(cs.warnings),
        "georeference": cs.georeference.to_dict() if getattr(cs, "georeference", None) is not None else None,
        "georeference_summary": getattr(cs, "georeference_summary", ""),
    }


def _labels(labels: list[str]) -> str:
    shown = ", ".join(labels[:_MAX_LISTED])
    return shown + (f", ... and {len(labels) - _MAX_LISTED} more" if len(labels) > _MAX_LISTED else "")


def format_summary(s: dict) -> str:
    lines = [f"file:     {s['source']}", f"format:   {s['format']}" + (f" {s['version']}" if s["version"] else "")
             + (f" ({s['version_source']})" if s.get("version_source") else "")]
    if s.get("chunk") is not None:
        lines.append(f"chunk:    {s['chunk']!r}" + (f", frame {s['frame']}" if s.get("frame") is not None else ""))
    lines.append(f"sensors:  {len(s['sensors'])}")
    for sen in s["sensors"]:
        head = f"  [{sen['id']}] {sen['label']} ({sen['type']}), {sen['cameras']} camera(s)"
        if "width" in sen:
            head += (f", {sen['width']}x{sen['height']} px, focal fx={sen['fx']:.6g} fy={sen['fy']:.6g}, "
                     f"principal point ({sen['cx']:.6g}, {sen['cy']:.6g})")
            if sen.get("skew"):
                head += f", skew {sen['skew']:.6g}"
        else:
            head += ", no calibration"
        lines.append(head)
        if sen.get("model"):
            lines.append(f"      model: {sen['model']}")
        if sen.get("projection"):
            lines.append(f"      projection: {sen['projection']} fisheye")
        if sen.get("rolling_shutter") is not None:
            lines.append(f"      rolling shutter: {'on' if sen['rolling_shutter'] else 'off'}")
        dist = sen.get("distortion") or {}
        lines.append("      distortion: " + (", ".join(f"{k}={v:.6g}" for k, v in dist.items()) or "none"))
    c = s["counts"]
    lines.append(f"cameras:  {c['aligned']} aligned, {c['unaligned']} unaligned, {c['disabled']} disabled")
    if s["unaligned"]:
        lines.append(f"  unaligned: {_labels(s['unaligned'])}")
    if s["disabled"]:
        lines.append(f"  disabled:  {_labels(s['disabled'])}")
    sizes = s["image_sizes"]
    if len(sizes) == 1:
        lines.append(f"image size: {next(iter(sizes))}")
    elif sizes:
        lines.append("image sizes: " + ", ".join(f"{k} ({n} cameras)" for k, n in sizes.items()))
    lines.append(f"scale:    {scale_sentence(s['metres_per_unit'], s['metres_per_unit_source'])}")
    if s["markers"]:
        done = [m for m in s["markers"] if m["position"] is not None]
        lines.append(f"markers:  {len(s['markers'])}, {len(done)} triangulated")
        for m in done:
            lines.append(f"  {m['label']}: {m['used']} projection(s), reprojection RMS {m['rms_px']:.3g} px")
    for b in s["scale_bars"]:
        ref = "no reference" if b["reference_m"] is None else f"reference {b['reference_m']:.6g} m"
        if b["length_m"] is not None:
            got = f", measures {b['length_m']:.6g} m"
        elif b["length_model_units"] is not None:
            got = f", measures {b['length_model_units']:.6g} model units"
        else:
            got = ""
        lines.append(f"scale bar {b['label']}: {ref}{got}" + (f" ({b['problem']})" if b["problem"] else ""))
    geo = s["georeference"]
    if geo is not None:
        from core.georef import crs_unit_factor

        unit = "m" if geo["origin"] is not None or crs_unit_factor(geo["crs"]) == 1.0 else "CRS units"
        lines.append(f"georeference: to {geo['output_crs'] or geo['kind'] + ' CRS'}, scale {geo['scale']:.9g}, "
                     f"{s['georeference_summary']}")
        for label, r in geo["residuals"].items():
            lines.append(f"  {label}: residual {r['residual']:.3g} {unit}" + ("" if r["used"] else " (outlier, not used)"))
    for w in s["warnings"]:
        lines.append(f"warning:  {w}")
    if s["up"] is not None:
        lines.append("up:       (" + ", ".join(f"{v:.6g}" for v in s["up"]) + ")")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    s = summary(load_cameras(args.path, chunk=args.chunk, frame=args.frame))
    print(json.dumps(s, indent=1) if args.json else format_summary(s))
    return 0
