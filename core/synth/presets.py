"""Synthetic survey configuration and the four presets (tiny, small, standard, large).

Every knob of the generator lives in `SynthConfig`; `preset(name, **overrides)` returns a preset with
some fields replaced. Counts are per plot; class order is `Vocabulary.default()` (ids 1..7).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

N_CLASSES = 7


@dataclass(frozen=True)
class SynthConfig:
    name: str = "custom"
    # -- reef ------------------------------------------------------------------------------------------
    n_plots: int = 1
    plot_size: tuple[float, float] = (4.0, 3.0)      # metres along x (survey lines) and y
    plot_gap: float = 4.0                             # metres between plots along x
    outer_stride: int = 3                             # substrate margin around a plot: every k-th grid line
    spacing: float = 0.04                             # substrate vertex spacing (m); colony edge target
    relief: float = 0.12                              # std of the substrate height field (m)
    colonies_per_class: tuple[int, ...] = (2, 2, 2, 2, 2, 2, 3)
    touch_prob: tuple[float, ...] = (0.3, 0.35, 0.35, 0.35, 0.25, 0.3, 0.7)  # placed touching a same-class colony
    size_scale: float = 1.0                           # multiplies every class's size range
    coarse: bool = False                              # mesh.ply gets blobby rods/fans (images keep them thin)
    # -- facet labels ----------------------------------------------------------------------------------
    label_accuracy: float = 0.87                      # target accuracy on colony facets
    bleed: float = 0.05                               # mean width (m) of labels bleeding into the substrate
    substrate_fp_patches: float = 0.08                # false coral patches on substrate per m^2
    # -- survey ----------------------------------------------------------------------------------------
    image_size: tuple[int, int] = (640, 360)
    focal_fraction: float = 0.5                       # fx = focal_fraction * width (GoPro-like wide lens)
    distortion: tuple[float, float, float, float, float] = (-0.25, 0.08, -0.004, 0.0006, -0.0004)  # k1 k2 k3 p1 p2
    altitude: tuple[float, float] = (1.3, 1.7)        # metres above the local reef
    forward_overlap: float = 0.7
    side_overlap: float = 0.6
    tilt_deg: float = 6.0                             # std of pitch / roll
    pitch_bias_deg: float = 4.0                       # mean forward tilt
    # -- SfM realism (docs/synth.md for the magnitudes); sfm="ideal" turns all of it off ------------------
    # Published SfM accuracy for reef plots: positions 1-1.5 cm RMSE (Young 2017), scale 0.08-3 % (Marre 2019,
    # Young 2017); orientation error and hole rates are not published: model choices.
    sfm: str = "realistic"                            # "realistic": the errors below; "ideal": exact reconstruction
    pose_noise_deg: float = 0.2                       # SfM error written to cameras.xml (images use true poses)
    pose_noise_m: float = 0.015
    scale_error: float = 0.01                         # std of each plot's scale error (relative), clipped at 2 std
    hole_min_views: int = 2                           # facets seen by fewer cameras become holes (0: none)
    overhang_fill: float = 0.6                        # hidden substrate under a colony raised by this share of the gap
    oblique_deg: float = 35.0                         # one strip per plot looking this far sideways (0: none)
    view_step: int = 1                                # pixel step of the visibility renders (2 misses thin rods)
    # -- rolling shutter (docs/synth.md); off by default, and then absent from truth/synth.json ----------
    rolling_shutter: bool = False                     # render row by row from a moving camera, write <rolling_shutter>
    readout_ms: float = 20.0                          # first row to last row
    swim_speed: float = 0.4                           # m/s along the line (horizontal image-top direction)
    turn_rate_deg: float = 8.0                        # std of each axis of the camera's angular velocity (deg/s)
    # -- coded targets (docs/synth.md); none by default, and then absent from truth/synth.json ----------
    markers: int = 0                                  # targets on the substrate along the plot edges
    marker_noise_px: float = 0.2                      # std of each axis of their image projections (px)
    # -- detector look-alikes --------------------------------------------------------------------------
    distractor_density: float = 0.2                   # non-colony patches per m^2 a detector may mistake for coral
    train_fraction: float = 0.82                      # "portions" split: first share of each plot (by x) trains
    split: str = "area"                               # "area": held out by area; "portions": the thesis's split
    test_area: str = "half"                           # "area" split: the last plot's far "half", or the whole "plot"
    # -- images ----------------------------------------------------------------------------------------
    images: bool = True                               # False: annotations only, no JPEGs (lifting benchmarks)
    jpeg_quality: int = 90
    sensor_noise: float = 0.012                       # std of additive sensor noise (0..1 scale)
    min_box_pixels: int = 30
    min_box_side: int = 4
    label_step: int = 1                               # instance maps (boxes) from every k-th pixel (k > 1: large)
    # -- bookkeeping -----------------------------------------------------------------------------------
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        if not self.rolling_shutter:  # surveys without it keep the bytes they had before the option existed
            for k in _ROLLING_SHUTTER_FIELDS:
                d.pop(k)
        if not self.markers:
            for k in _MARKER_FIELDS:
                d.pop(k)
        if self.label_step == 1:  # as above: the field is newer than the surveys that do not use it
            d.pop("label_step")
        return d


_MARKER_FIELDS = ("markers", "marker_noise_px")
_ROLLING_SHUTTER_FIELDS = ("rolling_shutter", "readout_ms", "swim_speed", "turn_rate_deg")



def sfm_settings(cfg: SynthConfig) -> dict:
    """The SfM errors a config applies: all zero when cfg.sfm is "ideal"."""
    if cfg.sfm not in ("ideal", "realistic"):
        raise ValueError(f"sfm must be 'ideal' or 'realistic', not {cfg.sfm!r}")
    on = cfg.sfm == "realistic"
    return {"pose_noise_deg": cfg.pose_noise_deg if on else 0.0, "pose_noise_m": cfg.pose_noise_m if on else 0.0,
            "scale_error": cfg.scale_error if on else 0.0, "hole_min_views": cfg.hole_min_views if on else 0,
            "oblique_deg": cfg.oblique_deg if on else 0.0}


PRESETS: dict[str, SynthConfig] = {
    # ~12 images 640x360, ~20K facets, every class at least twice: for tests (a few seconds).
    "tiny": SynthConfig(
        name="tiny", n_plots=1, plot_size=(3.6, 2.4), spacing=0.05,
        colonies_per_class=(2, 2, 3, 3, 2, 2, 3), size_scale=0.6, image_size=(640, 360),
        altitude=(1.1, 1.3), forward_overlap=0.6, side_overlap=0.5,
        split="portions",  # every tiny image sees most of the plot: no area is held out from all of them
        sfm="ideal",       # tests compare the renders with what the pipeline re-renders from mesh.ply + cameras.xml
    ),
    # ~100 images 1352x762, ~100K facets.
    "small": SynthConfig(
        name="small", n_plots=1, plot_size=(10.0, 6.0), spacing=0.05, relief=0.15,
        colonies_per_class=(3, 4, 8, 8, 6, 6, 9), image_size=(1352, 762),
        forward_overlap=0.75, side_overlap=0.65,
    ),
    # Shaped like the thesis's data set: three plots of ~300K facets, ~650 images (~532 train / 113 test).
    "standard": SynthConfig(
        name="standard", n_plots=3, plot_size=(14.0, 8.0), plot_gap=5.0, spacing=0.042, relief=0.18,
        colonies_per_class=(5, 7, 16, 16, 12, 11, 16), image_size=(1352, 762),
        forward_overlap=0.75, side_overlap=0.68, coarse=True, outer_stride=2,
    ),
    # A survey at real size: six plots at 2 cm, ~6M facets, ~2,200 images 5472x3648 (a 20 MP camera, fx = 0.62 W:
    # a ~22 mm-equivalent focal length), no images by design (annotations, truth and simulated detections only);
    # the instance maps that box the colonies (and count the views that make holes) sample every 8th pixel.
    "large": SynthConfig(
        name="large", n_plots=6, plot_size=(14.0, 8.0), plot_gap=5.0, spacing=0.02, relief=0.18,
        colonies_per_class=(5, 7, 16, 16, 12, 11, 16), image_size=(5472, 3648), focal_fraction=0.62,
        distortion=(-0.08, 0.02, 0.0, 0.0003, -0.0002), forward_overlap=0.75, side_overlap=0.68, outer_stride=2,
        images=False, label_step=8, view_step=8,
    ),
}


def preset(name: str, **overrides) -> SynthConfig:
    """A preset by name with some fields replaced (unknown names raise KeyError)."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    cfg = PRESETS[name]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return replace(cfg, **overrides) if overrides else cfg
