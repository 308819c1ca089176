"""ORM model of the survey store and colony inventory (SQLAlchemy 2). Schema: `migrations/`."""
from __future__ import annotations

import datetime as dt

from sqlalchemy import (
    JSON,
    BigInteger,
    LargeBinary,
    Boolean,
    Date,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.types import TypeDecorator
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

# BIGINT ids in PostgreSQL; INTEGER (rowid alias, autoincrement) in SQLite.
BigId = BigInteger().with_variant(Integer, "sqlite")

FILE_KINDS = (
    "mesh",
    "labels",
    "cameras",
    "images",
    "annotations",
    "split",
    "detections",
    "detector_checkpoint",
    "fpointnet_checkpoint",
    "truth_face_colony",
    "truth_face_labels",
    "truth_colonies",
)
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
ROLES = ("read", "write")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UtcDateTime(TypeDecorator):
    """`DateTime(timezone=True)` that stores every aware value as UTC: SQLite keeps no zone and would otherwise
    keep a +10:00 wall-clock time as if it were UTC. (Naive values are taken as UTC already.)"""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if isinstance(value, dt.datetime) and value.tzinfo is not None:
            return value.astimezone(dt.timezone.utc)
        return value


class Base(DeclarativeBase):
    type_annotation_map = {dict: JSON, list: JSON}


# Ids are never handed out twice (job params and API clients refer to rows by id): SQLite's AUTOINCREMENT
# (without it a deleted row's id comes back); PostgreSQL's SERIAL/BIGSERIAL sequences already never go back.
NEVER_REUSE_IDS = {"sqlite_autoincrement": True}


class Lab(Base):
    __tablename__ = "labs"
    __table_args__ = NEVER_REUSE_IDS
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)


class ApiKey(Base):
    __tablename__ = "api_keys"
    __table_args__ = NEVER_REUSE_IDS
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    lab_id: Mapped[int] = mapped_column(ForeignKey("labs.id", ondelete="CASCADE"), index=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)  # sha256 hex of the token
    prefix: Mapped[str] = mapped_column(String(12))  # first characters, to recognise a key in listings
    role: Mapped[str] = mapped_column(String(8))
    name: Mapped[str | None] = mapped_column(String(200))
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)
    lab: Mapped[Lab] = relationship()


class Site(Base):
    __tablename__ = "sites"
    __table_args__ = (UniqueConstraint("lab_id", "name", name="uq_sites_lab_name"), NEVER_REUSE_IDS)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    lab_id: Mapped[int] = mapped_column(ForeignKey("labs.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    region: Mapped[str | None] = mapped_column(String(200))
    latitude: Mapped[float | None] = mapped_column(Float)
    longitude: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)


class Survey(Base):
    __tablename__ = "surveys"
    __table_args__ = (Index("ix_surveys_site_date", "site_id", "date"), NEVER_REUSE_IDS)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(200))
    date: Mapped[dt.date] = mapped_column(Date)
    notes: Mapped[str | None] = mapped_column(Text)
    plot: Mapped[str | None] = mapped_column(String(200))  # the plot the survey covers, as the lab names it
    archived: Mapped[bool] = mapped_column(Boolean, default=False)
    # Metres per mesh unit (core/units.py); None = unknown. Source: "user", or "cameras" (the camera file's).
    metres_per_unit: Mapped[float | None] = mapped_column(Float)
    metres_per_unit_source: Mapped[str | None] = mapped_column(String(200))
    # The job whose colonies are the survey's result, chosen with PUT /surveys/{id}/current; NULL: the latest
    # succeeded colony-producing job (services/api/current.py). (use_alter: surveys and jobs refer to each other.)
    current_job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL", use_alter=True, name="fk_surveys_current_job_id"))
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)
    site: Mapped[Site] = relationship()


class SurveyFile(Base):
    """One uploaded file of a survey. Only the latest upload of a kind (per image name / detection set) is kept."""

    __tablename__ = "survey_files"
    __table_args__ = (
        # one row per (survey, kind, name): one mesh, one cameras file, ... per survey, one image per name, one
        # detection set per name. Enforced here, so concurrent replaces cannot both insert (migration 0008).
        Index("uq_survey_files_survey_kind_name", "survey_id", "kind", "name", unique=True),
        Index("ix_survey_files_sha256", "sha256"),
        NEVER_REUSE_IDS,
    )
    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    survey_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(32))
    # images: the image name; detections: the detection set name; other kinds: the kind.
    name: Mapped[str] = mapped_column(String(500))
    original_name: Mapped[str] = mapped_column(String(500))
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(BigInteger)
    warnings: Mapped[list] = mapped_column(JSON, default=list)
    meta: Mapped[dict] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        Index("ix_jobs_survey_created", "survey_id", "id"),
        Index("ix_jobs_state", "state"),
        NEVER_REUSE_IDS,
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    survey_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(32))
    params: Mapped[dict] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(16), default="queued")
    stage: Mapped[str | None] = mapped_column(String(100))
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    log: Mapped[str] = mapped_column(Text, default="")
    error: Mapped[str | None] = mapped_column(Text)
    traceback: Mapped[str | None] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=1)  # executions: retries and takeovers after a lost worker
    recoveries: Mapped[int] = mapped_column(Integer, default=0, server_default="0")  # re-queued by the reaper
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    worker_id: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(UtcDateTime)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UtcDateTime)
    updated_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow, onupdate=utcnow)
    # A result job submitted while the survey's current result (`carry_from_job_id`) had reviewers' edits: true
    # re-applies them to this job's result when it finishes, false leaves them with the old one
    # (services/store/carry.py). NULL: no edits to carry.
    carry_edits: Mapped[bool | None] = mapped_column(Boolean)
    carry_from_job_id: Mapped[int | None] = mapped_column(Integer)


class Colony(Base):
    """One coral colony found in a survey. `site_id` is denormalised from the survey for the inventory queries.

    The world box columns are named box_xmin..box_zmax (PostgreSQL reserves xmin/xmax as system columns).
    """

    __tablename__ = "colonies"
    __table_args__ = (
        Index("ix_colonies_survey_id", "survey_id", "id"),
        Index("ix_colonies_site_id", "site_id", "id"),
        Index("ix_colonies_class_name", "class_name", "id"),
        Index("ix_colonies_score_id", "score", "id"),
        Index("ix_colonies_planar_id", "planar_area", "id"),
        Index("ix_colonies_surface_id", "surface_area", "id"),
        Index("ix_colonies_height_id", "height", "id"),
        Index("ix_colonies_survey_class", "survey_id", "class_name"),
        Index("ix_colonies_job", "job_id"),
        Index("ix_colonies_site_track", "site_id", "track_id"),
        Index("ix_colonies_job_retired", "job_id", "retired_by_edit_id"),
        NEVER_REUSE_IDS,
    )
    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    survey_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    method: Mapped[str] = mapped_column(String(32))
    class_id: Mapped[int] = mapped_column(Integer)
    class_name: Mapped[str] = mapped_column(String(200))
    score: Mapped[float] = mapped_column(Float, default=0.0)
    xmin: Mapped[float] = mapped_column("box_xmin", Float)
    ymin: Mapped[float] = mapped_column("box_ymin", Float)
    zmin: Mapped[float] = mapped_column("box_zmin", Float)
    xmax: Mapped[float] = mapped_column("box_xmax", Float)
    ymax: Mapped[float] = mapped_column("box_ymax", Float)
    zmax: Mapped[float] = mapped_column("box_zmax", Float)
    cx: Mapped[float] = mapped_column(Float)
    cy: Mapped[float] = mapped_column(Float)
    cz: Mapped[float] = mapped_column(Float)
    surface_area: Mapped[float] = mapped_column(Float, default=0.0)
    planar_area: Mapped[float] = mapped_column(Float, default=0.0)
    height: Mapped[float] = mapped_column(Float, default=0.0)
    max_diameter: Mapped[float | None] = mapped_column(Float)
    perpendicular_width: Mapped[float | None] = mapped_column(Float)
    hemi_ellipsoid_volume: Mapped[float | None] = mapped_column(Float)
    convex_hull_volume: Mapped[float | None] = mapped_column(Float)
    rugosity: Mapped[float | None] = mapped_column(Float)
    n_views: Mapped[int | None] = mapped_column(Integer)
    n_faces: Mapped[int | None] = mapped_column(Integer)
    footprint: Mapped[list | None] = mapped_column(JSON)  # [[x, y], ...] ring in site coordinates
    # planar outline (core/lifting/outline.py): GeoJSON Polygon/MultiPolygon on the ground plane, holes kept
    outline: Mapped[dict | None] = mapped_column(JSON)
    outline_area: Mapped[float | None] = mapped_column(Float)
    perimeter: Mapped[float | None] = mapped_column(Float)
    # services.store.faces encodes them; None for box-only colonies
    face_ids: Mapped[bytes | None] = mapped_column(LargeBinary, deferred=True)
    track_id: Mapped[int | None] = mapped_column(Integer)  # set by compare jobs; one id per site
    # The review loop (services/store/edits.py): where the colony came from, its version (+1 on every change, the
    # optimistic-concurrency check), whether a reviewer looked at it, and the edit that took it out of the
    # reviewed result (NULL: part of it). parent_ids: the colonies a merge/split made it from.
    origin: Mapped[str] = mapped_column(String(8), default="lifted", server_default="lifted")
    version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    review_status: Mapped[str] = mapped_column(String(12), default="unreviewed", server_default="unreviewed")
    retired_by_edit_id: Mapped[int | None] = mapped_column(Integer)
    parent_ids: Mapped[list | None] = mapped_column(JSON)
    confidence: Mapped[float | None] = mapped_column(Float)  # core/review/confidence.py, in [0, 1]
    doubts: Mapped[list | None] = mapped_column(JSON)  # [{"code", "text"}, ...]
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)


ORIGINS = ("lifted", "edited", "added")
REVIEW_STATUSES = ("unreviewed", "confirmed", "edited")
EDIT_KINDS = ("confirm", "reject", "reclassify", "merge", "split", "add", "reshape")


class ColonyEdit(Base):
    """One reviewer's edit of a survey's result (services/store/edits.py): who (key, lab), when (UTC), what was
    asked (`params`), the colonies before and after (snapshots of their rows, mesh units, facet ids kept so an
    undo restores them exactly), `inputs`/`outputs`: the colony ids acted on and those it left changed or made."""

    __tablename__ = "colony_edits"
    __table_args__ = (Index("ix_colony_edits_survey", "survey_id", "id"), Index("ix_colony_edits_job", "job_id", "id"),
                      NEVER_REUSE_IDS)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    survey_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    kind: Mapped[str] = mapped_column(String(16))
    key_id: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"))
    lab_id: Mapped[int] = mapped_column(ForeignKey("labs.id", ondelete="CASCADE"))
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)
    params: Mapped[dict] = mapped_column(JSON, default=dict)
    before: Mapped[list] = mapped_column(JSON, default=list)
    after: Mapped[list] = mapped_column(JSON, default=list)
    touched: Mapped[dict] = mapped_column(JSON, default=dict)  # {"inputs": [ids], "outputs": [ids]}
    note: Mapped[str | None] = mapped_column(Text)
    undone_at: Mapped[dt.datetime | None] = mapped_column(UtcDateTime)
    undone_by_key_id: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"))
    carried_from_id: Mapped[int | None] = mapped_column(ForeignKey("colony_edits.id", ondelete="SET NULL"))


class Detection(Base):
    """A 2D detection of a named detection set (uploaded COCO results, or written by a detect job)."""

    __tablename__ = "detections"
    __table_args__ = (Index("ix_detections_survey_set", "survey_id", "set_name"), NEVER_REUSE_IDS)
    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    survey_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    set_name: Mapped[str] = mapped_column(String(200))
    image_name: Mapped[str] = mapped_column(String(500))
    class_id: Mapped[int] = mapped_column(Integer)
    class_name: Mapped[str | None] = mapped_column(String(200))
    x0: Mapped[float] = mapped_column(Float)
    y0: Mapped[float] = mapped_column(Float)
    x1: Mapped[float] = mapped_column(Float)
    y1: Mapped[float] = mapped_column(Float)
    score: Mapped[float] = mapped_column(Float)


class DetectionLift(Base):
    """Which colony of a job a 2D detection supports (core.pipeline returns no per-detection 3D box, so
    none is stored: the colony's box is the lifted geometry)."""

    __tablename__ = "detection_lifts"
    __table_args__ = (
        Index("ix_lifts_colony", "colony_id"),
        Index("ix_lifts_detection", "detection_id"),
        Index("ix_lifts_job", "job_id"),
        NEVER_REUSE_IDS,
    )
    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    detection_id: Mapped[int] = mapped_column(ForeignKey("detections.id", ondelete="CASCADE"))
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    colony_id: Mapped[int | None] = mapped_column(ForeignKey("colonies.id", ondelete="SET NULL"))


class ColonyTransition(Base):
    """One transition a compare job found between two surveys of a site (TagLab's correspondences, NOAA's
    transitions): type same|grow|shrink|born|dead|fission|fusion, the colonies (colonies.id) on each side,
    and their total 3D surface areas in survey A's mesh units^2 (B's rescaled by the registration's scale).
    detail: the rest of core.change's transition (fragments, moved fractions, label ratio)."""

    __tablename__ = "colony_transitions"
    __table_args__ = (
        Index("ix_colony_transitions_job", "job_id"),
        Index("ix_colony_transitions_pair", "survey_a_id", "survey_b_id"),
        NEVER_REUSE_IDS,
    )
    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    survey_a_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    survey_b_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"))
    type: Mapped[str] = mapped_column(String(16))
    class_name: Mapped[str] = mapped_column(String(200))
    colonies_a: Mapped[list] = mapped_column(JSON, default=list)
    colonies_b: Mapped[list] = mapped_column(JSON, default=list)
    area_a: Mapped[float] = mapped_column(Float, default=0.0)
    area_b: Mapped[float] = mapped_column(Float, default=0.0)
    detail: Mapped[dict] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)


class EvaluationReport(Base):
    __tablename__ = "evaluation_reports"
    __table_args__ = NEVER_REUSE_IDS
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), unique=True)
    survey_id: Mapped[int] = mapped_column(ForeignKey("surveys.id", ondelete="CASCADE"), index=True)
    method: Mapped[str] = mapped_column(String(32))
    tau_values: Mapped[list] = mapped_column(JSON, default=list)
    report: Mapped[dict] = mapped_column(JSON, default=dict)
    map: Mapped[float | None] = mapped_column(Float)
    counts: Mapped[dict] = mapped_column(JSON, default=dict)
    # Paths of the Markdown report and PNG plots: absolute, or relative to the storage dir.
    md_path: Mapped[str | None] = mapped_column(String(1000))
    png_paths: Mapped[list] = mapped_column(JSON, default=list)
    created_at: Mapped[dt.datetime] = mapped_column(UtcDateTime, default=utcnow)
