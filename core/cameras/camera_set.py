"""A camera file's cameras (`CameraSet`: image label -> `Camera`) and what the file says about their world
frame and where it came from (`FileReference`, frozen, built by the reader and passed at construction)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.cameras.camera import Camera


@dataclass(frozen=True, eq=False)
class FileReference:
    """What a camera file says about its reference frame, and its provenance.

    Provenance: `source` (the file read), `format` ("metashape", "metashape-project", "colmap-text", ...),
    `format_version`, and for Metashape projects `version_source` (what the version was read from),
    `schema_version` and `software_version`.

    Frame: `up` (3,) float64, the world "up" direction when the file's reference system defines one, else
    None. `metres_per_unit`: metres per unit of the world frame the poses are in (which is the frame of a
    mesh exported with them), None when the file does not say; `metres_per_unit_source` says where it came
    from (a short phrase, for `reeflift cameras info` and the survey record). `crs`: the chunk's CRS as
    written (WKT). `georeference`: markers with references give a core.georef.Georeference (world -> the
    chunk's CRS), `georeference_summary` its one-line account. `chunk_to_world` (4, 4): world <- chunk
    internal frame (Metashape, for the project's own mesh); `chunk_label`, `frame_id`: the chunk and frame
    of a Metashape project.

    Content: `markers` (marker id -> core.markers.Marker) and `scale_bars` ([core.markers.ScaleBar]) of
    readers that have them; `photos` (camera label -> photo path as a Metashape project stores it);
    `mesh_member` (the path of the project's mesh); `warnings` (what the reader wants the user to know).
    """

    source: str = ""
    format: str = ""
    format_version: str = ""
    version_source: str = ""
    schema_version: str | None = None
    software_version: str | None = None
    up: np.ndarray | None = None
    metres_per_unit: float | None = None
    metres_per_unit_source: str = ""
    crs: str = ""
    georeference: object | None = None  # core.georef.Georeference (not imported: core.georef imports cameras)
    georeference_summary: str = ""
    chunk_to_world: np.ndarray | None = None
    chunk_label: str | None = None
    frame_id: int | None = None
    markers: dict = field(default_factory=dict)
    scale_bars: list = field(default_factory=list)
    photos: dict[str, str] = field(default_factory=dict)
    mesh_member: str | None = None
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        mpu = self.metres_per_unit
        if mpu is not None and not (np.isfinite(mpu) and mpu > 0):
            raise ValueError(f"metres_per_unit must be a finite number > 0 or None, found {mpu!r}")
        object.__setattr__(self, "metres_per_unit", None if mpu is None else float(mpu))
        object.__setattr__(self, "up", None if self.up is None else np.asarray(self.up, dtype=np.float64))


def _delegate(name: str) -> property:
    return property(lambda self: getattr(self.reference, name),
                    doc=f"`FileReference.{name}` of the set's `reference`.")


class CameraSet(dict):
    """Mapping image label -> `Camera`, plus the labels that could not be used and the file's `reference`.

    `unaligned`: cameras the SfM could not place (no pose). `disabled`: cameras switched off in the project.
    `sensors`: sensor id -> description (for `reeflift cameras info`). `reference`: a `FileReference`; its
    fields read as attributes of the set too (`cs.up`, `cs.metres_per_unit`, `cs.markers`, ...), and none of
    them can be assigned: a reader builds the record and then the set.
    """

    def __init__(self, cameras=(), *, unaligned=(), disabled=(), sensors=None,
                 reference: FileReference | None = None):
        super().__init__()
        for cam in cameras:
            self[cam.label] = cam
        self.__dict__.update(_unaligned=list(unaligned), _disabled=list(disabled), _sensors=dict(sensors or {}),
                             _reference=reference if reference is not None else FileReference())

    @property
    def unaligned(self) -> list[str]:
        return self._unaligned

    @property
    def disabled(self) -> list[str]:
        return self._disabled

    @property
    def sensors(self) -> dict[str, dict]:
        return self._sensors

    @property
    def reference(self) -> FileReference:
        return self._reference

    def __setattr__(self, name, value):
        raise AttributeError(f"CameraSet.{name} cannot be set: build the FileReference and pass it at construction")

    def with_reference(self, reference: FileReference) -> CameraSet:
        """The same cameras and labels with another record (a reader's later step: `dataclasses.replace`
        the record, then this)."""
        return CameraSet(self.values(), unaligned=self.unaligned, disabled=self.disabled, sensors=self.sensors,
                         reference=reference)

    def find(self, image_name: str) -> Camera | None:
        """The camera of an image file name: exact label, else the name without its extension."""
        if image_name in self:
            return self[image_name]
        no_ext = image_name.rsplit(".", 1)[0] if "." in image_name.rsplit("/", 1)[-1] else image_name
        if no_ext in self:
            return self[no_ext]
        base = image_name.rsplit("/", 1)[-1]
        if base in self:
            return self[base]
        stem = base.rsplit(".", 1)[0]
        return self.get(stem)


# The record's fields read as the set's own attributes (read-only), as they did before the record existed.
for _name in FileReference.__dataclass_fields__:
    setattr(CameraSet, _name, _delegate(_name))
del _name
