"""The survey-input options every command that loads a survey folder shares: --mesh, --cameras, --chunk, --frame."""
from __future__ import annotations


def add_survey_options(parser) -> None:
    parser.add_argument("--cameras", metavar="PATH", default=None,
                        help="camera file or Metashape project (.psx with its .files/ folder, or .psz); default: "
                             "the folder's cameras.xml|json, COLMAP model, or its one project")
    parser.add_argument("--chunk", metavar="LABEL", default=None,
                        help="chunk of a Metashape project (default: the active chunk)")
    parser.add_argument("--frame", metavar="ID", type=int, default=None,
                        help="frame of a multi-frame chunk (its id; such a chunk needs it)")
    parser.add_argument("--mesh", metavar="PATH", default=None,
                        help="mesh file (default: the folder's mesh.ply|obj|off, else the project's own mesh)")


def survey_inputs(args) -> dict:
    """load_survey keyword arguments from the options."""
    return {"cameras_path": args.cameras, "chunk": args.chunk, "frame": args.frame, "mesh_path": args.mesh}
