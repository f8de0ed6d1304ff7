"""Fitting configuration: one dataclass of plain values, with named presets.

Every number the paper gives is a default here (k = 5 surfels per face,
v = 0.5, refinement MLP 8 x 256 with L = 8/4/4/4, the loss weights, tau =
4 mm, tau_s = 0.4); everything the paper leaves open has a field too.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from dytact_core.errors import ConfigError
from dytact_core.fit.fields import check_device, check_value, field_types, typed_value
from dytact_core.losses import LossWeights
from dytact_core.surfels.refine import RefineConfig


MAX_ITERATIONS = 1_000_000  # steps per window: over 300x the paper's 3000
MAX_SURFELS_PER_FACE = 64  # the paper binds 5
MAX_THREADS = 1024
# Seeds below 2**32: torch's generators take 64 bits and numpy's any size, but the cycled frame
# order seeds torch with seed * 1_000_003 + cycle, which must stay under 2**64.
SEED_LIMIT = 2**32


@dataclass(frozen=True)
class LearningRates:
    """Adam learning rates per parameter kind.

    Hand surfels live in triangle-normalised units (GaussianAvatars' rates);
    object surfels in metres, so their position rate is in metres per step.

    `hand_shape` is slow on purpose. The shape correction does not find the
    subject's true shape: it takes up what the template cannot express (skin
    detail, part of the pose error), and at 1e-2 it made the handover's left
    hand worse than the tracker's (rest-pose vertex error 1.35 -> 3.6-3.8 mm
    on two fitting seeds). At 2e-3 the benchmark handover's fitted hand mesh
    against the true object scored F1 0.717 / 0.748 / 0.741 on fitting seeds
    0-2 (at 1e-2: 0.621 / 0.683 / 0.690); the sphere grasp (seed 0) kept its
    vertex F1 (0.911 against 0.918), which switching the correction off
    (`hand_shape_refine=false`) lost (0.868).
    """

    hand_means: float = 5e-3
    hand_quats: float = 1e-3
    hand_scales: float = 1.7e-2
    object_means: float = 1.6e-5
    object_quats: float = 1e-3
    object_scales: float = 5e-3
    opacities: float = 5e-2
    colors: float = 2.5e-3
    pose_quats: float = 1e-3
    pose_trans: float = 2e-4
    hand_pose: float = 2e-3
    hand_transl: float = 2e-4
    hand_shape: float = 2e-3
    shading: float = 5e-3
    refine: float = 1e-4


@dataclass(frozen=True)
class DensityConfig:
    """Density control shared by hands and objects (2DGS / gsplat defaults)."""

    enabled: bool = True
    grow_grad2d: float = 2e-4
    grow_scale3d: float = 0.01
    prune_opa: float = 0.005
    reset_opacity: float = 0.01
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 3000
    # Contact-guided control (DyTact): isotropy loss and a lower growth
    # threshold inside contact voxels. grad_factor is ours: the paper gives none.
    contact_guided: bool = True
    contact_grad_factor: float = 0.5


@dataclass(frozen=True)
class FitConfig:
    """Everything a fit needs besides the capture.

    Attributes
    ----------
    preset : name of the preset this config started from (for the record)
    iterations : optimisation steps per window (at most MAX_ITERATIONS)
    window : frames per window (0: the whole sequence is one window)
    stride : frames between window starts (0: equal to `window`, no overlap)
    hand_model : "procedural" or "mano"; mano_dir: where MANO_*.pkl lie
        (None: $DYTACT_MANO_DIR)
    surfels_per_face, position_var : the binding's initialisation (paper: 5, 0.5; at most
        MAX_SURFELS_PER_FACE surfels per face)
    hand_opacity_init, object_opacity_init : starting opacity of the hand and
        object surfels. 2DGS starts every splat at 0.1 because a point cloud
        says nothing about occupancy; surfels bound to a solid hand or sampled
        on an object's surface start opaque (0.9)
    use_refine, refine : the time-dependent refinement MLP (paper; on in the
        "paper" preset, off in "cpu": see :func:`preset`)
    shading : surfel colours are albedos lit by a learnt static SH irradiance of
        their world normals (dytact_core.surfels.shading; default True); False:
        one fixed colour per surfel, as in the paper
    camera_gains : one colour gain (red, green, blue) per training camera,
        applied to its renders of the hands and the object: a rig's cameras
        differ in exposure and white balance, and one colour per surfel cannot
        match them all. Estimated at each re-tracking step, in closed form,
        from the frames fitted so far (fit.appearance.estimate_camera_gains); their
        geometric mean over the cameras is 1, so held-out views and exports
        see the average camera. Off by default (docs/method.md has the numbers)
    hand_pose_refine : learn a per-frame correction of each hand's tracked pose
        (axis-angle of every joint, translation), posed through LBS (default
        True); the paper keeps the tracked MANO fixed (False). The visible
        parts of the hand correct the pose of the parts no camera sees
    hand_shape_refine : with hand_pose_refine, also learn one correction of each
        hand's shape parameters (betas) for the whole sequence (default True;
        without hand_pose_refine the tracked MANO is used as it is)
    object_surfels : how many object init points to keep (random subset), 0 = all
    use_object_track : start each frame's object pose also from the capture's own
        object poses (``Capture.object_poses``, which importers take from the
        dataset's annotation) where it has them; the training images choose
        between them and the other candidates (default True)
    object_follow_distance : a new frame's object pose follows the rigid motion of
        the tracked hand vertices within this distance (metres) of the object; 0 = copy
    retrack : fractions of a window's steps at which every frame's object pose is
        chosen again from its current pose and the poses carried from the
        previous frame, by the training images (default (0.1, 0.3, 0.6); () = never)
    retrack_search : when re-tracking, refine each frame's chosen pose by a local search
        of steps this size (metres) and half of it, shifted along and turned
        about the world axes, kept where the training images agree (0: none)
    cameras_per_step : cameras rendered per step (0 = all); a random subset each step
    image_scale : resize factor applied to the capture's images before fitting
    coarse_steps, coarse_scale : the first `coarse_steps` steps of each window
        render and compare at `coarse_scale` times the fitting resolution
        (default 0: none)
    frame_order : which frame of the window each step fits: "random" (default)
        draws each step's frame independently; "cycle" visits every frame
        once per len(window) steps, in a fresh random order each round
    tau : contact threshold (metres, MANUS: 4 mm)
    readout : what a hand surfel's distance d is measured to: "disks" (default),
        the nearest object surfel's disk of radius `readout_extent` standard
        deviations, the surface the surfels render; or "centres", the nearest
        object surfel centre (MANUS), which overstates d by up to half the
        spacing of the object surfels
    readout_min_opacity : object surfels fainter than this are left out of the
        readout (default 0.1); 0 keeps every surfel. Faint surfels are the
        ones off the surface: on the benchmark's handover, 37% of those below
        opacity 0.1 lie over 1 mm outside the true object, 10% of those above
        0.9. Every frame, they bring the object a little closer to the hand
        skin that is near it but not touching, and the accumulated map sums
        those small contact values into false contact
    readout_offset : metres taken off every readout distance d (default 0). The
        object surfels settle inside the true surface (a median 1.2-1.5 mm on
        the benchmark's captures: the soft outline of a 2D Gaussian pulls them
        in), so d to them overstates the distance to the object by about that
    hand_readout : where the hand side of d is measured from: "mesh" (default),
        six points per face (corners and edge midpoints) of the hand mesh the
        surfels are bound to, posed with the fit's pose and shape corrections;
        or "surfels", every hand surfel centre (the paper). The contact surface
        faces the object, so cameras rarely see it: there the corrected mesh
        is the better estimate, and the surfels' free offsets only add noise
    vertex_values : how a frame's per-vertex contact is taken from the readout points:
        "faces" (default), the mean over the points of the faces around the
        vertex; or "corners" (needs hand_readout "mesh"), the value at the
        vertex itself, the mesh samples at its position. The ground truth is
        defined at the vertices; the face mean spreads every contact over a
        ring of faces, and summed over frames those small values cross the
        accumulated map's 0.5
    backend : rasterizer backend ("auto", "cpu", "torch", "gsplat")
    convention : the rendering function (dytact_core.render): None (default:
        "projected" on the CPU backends, "gsplat" on the gsplat backend),
        "projected" or "gsplat" (gsplat's exactly, on every backend). On the
        benchmark's sphere and handover, one fit each, "gsplat" on CPU gave
        1.3-1.6 dB lower held-out PSNR and lower contact F1 with these
        defaults, which were tuned on "projected"
    device : torch device string
    seed : seeds the initialisation, the frame/camera sampling and the splits; an
        integer in [0, 2**32), which every generator seeded from it accepts
    threads : torch intra-op threads (0 = leave torch's default; at most MAX_THREADS)
    background : colour behind the surfels, the same as the masked targets'
    background_model : what the renders are composited over: "images" (default),
        each camera's background image, against the whole captured image: the
        capture's plates where it has them, else a per-pixel median over the
        frames where a pixel is background (by the masks grown by
        `mask_tolerance` + 1 px; without masks, see `background_margin`).
        Pixels no frame shows as background keep the masked target. Or
        "solid": the `background` colour, against targets masked to it
    mask_tolerance : pixels (at the fitting resolution) a foreground mask may be
        off: the silhouette term skips a band this wide either side of each
        mask's boundary (0: none)
    background_margin : without masks or plates, the background is estimated
        from the frames alone: first the median over all frames, then, at the
        start of each window and at each re-tracking step, again over the
        frames fitted so far where the pixel lies more than this many pixels
        (at the fitting resolution) outside the model's own render (its
        footprint); pixels inside every frame's footprint are filled in from
        their surroundings. 0: the median over all frames throughout
    log_every : progress-bar refresh period in steps
    """

    preset: str = "paper"
    iterations: int = 3000
    window: int = 0
    stride: int = 0
    hand_model: str = "procedural"
    mano_dir: str | None = None
    surfels_per_face: int = 5
    position_var: float = 0.5
    hand_opacity_init: float = 0.9
    object_opacity_init: float = 0.9
    use_refine: bool = True
    hand_pose_refine: bool = True
    hand_shape_refine: bool = True
    shading: bool = True
    camera_gains: bool = False
    refine: RefineConfig = field(default_factory=RefineConfig)
    object_surfels: int = 0
    object_follow_distance: float = 0.01
    use_object_track: bool = True
    retrack: tuple[float, ...] = (0.1, 0.3, 0.6)
    retrack_search: float = 0.0
    cameras_per_step: int = 0
    image_scale: float = 1.0
    coarse_steps: int = 0
    coarse_scale: float = 0.5
    frame_order: str = "random"
    tau: float = 0.004
    readout: str = "disks"
    readout_extent: float = 1.0
    readout_min_opacity: float = 0.1
    readout_offset: float = 0.001
    hand_readout: str = "mesh"
    vertex_values: str = "corners"
    lr: LearningRates = field(default_factory=LearningRates)
    losses: LossWeights = field(default_factory=LossWeights)
    density: DensityConfig = field(default_factory=DensityConfig)
    backend: str = "auto"
    convention: str | None = None
    device: str = "cpu"
    seed: int = 0
    threads: int = 0
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    background_model: str = "images"
    mask_tolerance: int = 2
    background_margin: int = 6
    log_every: int = 10

    def __post_init__(self) -> None:
        _check_types(self)
        positive = {"iterations": self.iterations, "surfels_per_face": self.surfels_per_face,
                    "image_scale": self.image_scale, "tau": self.tau, "log_every": self.log_every}
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"FitConfig: field {name!r} must be positive, got {value!r}")
        for name in ("window", "stride", "object_surfels", "cameras_per_step", "threads", "coarse_steps",
                     "mask_tolerance", "background_margin"):
            if getattr(self, name) < 0:
                raise ConfigError(f"FitConfig: field {name!r} must be >= 0, got {getattr(self, name)!r}")
        # Upper bounds, checked before any work: past them a fit runs or allocates until it is killed.
        for name, top in (("iterations", MAX_ITERATIONS), ("surfels_per_face", MAX_SURFELS_PER_FACE),
                          ("threads", MAX_THREADS)):
            if getattr(self, name) > top:
                raise ConfigError(f"FitConfig: field {name!r} must be at most {top}, got {getattr(self, name)!r}")
        if not 0 <= self.seed < SEED_LIMIT:
            raise ConfigError(f"FitConfig: field 'seed' must be an integer in [0, 2**32), got {self.seed!r}")
        for name in ("hand_opacity_init", "object_opacity_init"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"FitConfig: field {name!r} must be in (0, 1), got {getattr(self, name)!r}")
        if self.stride and (not self.window or self.stride > self.window):
            raise ConfigError(f"FitConfig: field 'stride' must be in [1, window={self.window}], got {self.stride}")
        if self.hand_model not in ("procedural", "mano"):
            raise ConfigError(f"FitConfig: field 'hand_model' must be 'procedural' or 'mano', got {self.hand_model!r}")
        if self.frame_order not in FRAME_ORDERS:
            raise ConfigError(f"FitConfig: field 'frame_order' must be one of {FRAME_ORDERS}, got {self.frame_order!r}")
        if not 0.0 < self.coarse_scale <= 1.0:
            raise ConfigError(f"FitConfig: field 'coarse_scale' must be in (0, 1], got {self.coarse_scale!r}")
        if self.readout not in ("centres", "disks"):
            raise ConfigError(f"FitConfig: field 'readout' must be 'centres' or 'disks', got {self.readout!r}")
        if self.hand_readout not in ("mesh", "surfels"):
            raise ConfigError(f"FitConfig: field 'hand_readout' must be 'mesh' or 'surfels', got {self.hand_readout!r}")
        if self.vertex_values not in VERTEX_VALUES:
            raise ConfigError(f"FitConfig: field 'vertex_values' must be one of {VERTEX_VALUES}, got "
                              f"{self.vertex_values!r}")
        if self.vertex_values == "corners" and self.hand_readout != "mesh":
            raise ConfigError(f"FitConfig: field 'vertex_values' 'corners' needs hand_readout 'mesh', got "
                              f"{self.hand_readout!r} (with the surfel readout set vertex_values=faces)")
        if not (0.0 <= self.readout_extent < float("inf")):
            raise ConfigError(f"FitConfig: field 'readout_extent' must be finite and >= 0, got {self.readout_extent!r}")
        if not 0.0 <= self.retrack_search < 0.1:
            raise ConfigError(f"FitConfig: field 'retrack_search' must be in [0, 0.1) metres, got "
                              f"{self.retrack_search!r}")
        if not 0.0 <= self.readout_offset < self.tau:
            raise ConfigError(f"FitConfig: field 'readout_offset' must be in [0, tau={self.tau}), got "
                              f"{self.readout_offset!r}")
        if not 0.0 <= self.readout_min_opacity < 1.0:
            raise ConfigError(f"FitConfig: field 'readout_min_opacity' must be in [0, 1), got "
                              f"{self.readout_min_opacity!r}")
        if self.backend not in ("auto", "cpu", "torch", "gsplat"):
            raise ConfigError(f"FitConfig: field 'backend' must be auto|cpu|torch|gsplat, got {self.backend!r}")
        if self.convention not in (None, "projected", "gsplat"):
            raise ConfigError(f"FitConfig: field 'convention' must be projected|gsplat (or null), got "
                              f"{self.convention!r}")
        if self.background_model not in BACKGROUND_MODELS:
            raise ConfigError(f"FitConfig: field 'background_model' must be one of {BACKGROUND_MODELS}, got "
                              f"{self.background_model!r}")
        if len(self.background) != 3:
            raise ConfigError(f"FitConfig: field 'background' must have 3 values, got {self.background!r}")

    @property
    def reduce(self) -> str:
        """The :func:`dytact_core.contact.frame_maps` rule of `vertex_values`."""
        from dytact_core.contact import vertex_rule

        return vertex_rule(self.vertex_values)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        return _from_dict(cls, d, "FitConfig")

    def override(self, **changes) -> "FitConfig":
        """A copy with fields changed; nested fields as "density.enabled" style keys."""
        return apply_overrides(self, changes)


_NESTED = {"refine": RefineConfig, "lr": LearningRates, "losses": LossWeights, "density": DensityConfig}


def _check_types(config: FitConfig) -> None:
    """Every field of `config` and of its sections has its annotated type (before any range check
    compares it), and the device exists here."""
    for f in fields(config):
        check_value(getattr(config, f.name), field_types(FitConfig)[f.name], "FitConfig", f.name)
    for head, cls in _NESTED.items():
        for f in fields(cls):
            check_value(getattr(getattr(config, head), f.name), field_types(cls)[f.name], "FitConfig",
                        f"{head}.{f.name}")
    check_device(config.device, "FitConfig")


def _from_dict(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping of fields, got {d!r}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown}")
    kwargs = {}
    for key, value in d.items():
        if cls is FitConfig and key in _NESTED and isinstance(value, dict):
            value = _from_dict(_NESTED[key], value, f"{where}.{key}")
        else:
            value = typed_value(cls, key, value, where, key, text=False)
        kwargs[key] = value
    return cls(**kwargs)


def apply_overrides(config: FitConfig, changes: dict) -> FitConfig:
    """Apply {"iterations": 100, "density.enabled": False, ...} to a config.

    A string for a field of another type is parsed as that type
    ("100", "false", "0.5,0.5,0.5"), as ``--set KEY=VALUE`` gives; every
    value is checked against its field's type (:mod:`dytact_core.fit.fields`).
    """
    flat: dict = {}
    nested: dict[str, dict] = {}
    for key, value in changes.items():
        head, _, tail = key.partition(".")
        if tail:
            if head not in _NESTED:
                raise ConfigError(f"FitConfig: {head!r} has no nested fields (in override {key!r})")
            if tail not in {f.name for f in fields(_NESTED[head])}:
                raise ConfigError(f"FitConfig: unknown field {key!r}")
            nested.setdefault(head, {})[tail] = typed_value(_NESTED[head], tail, value, "FitConfig", key, text=True)
        else:
            if head not in {f.name for f in fields(FitConfig)}:
                raise ConfigError(f"FitConfig: unknown field {key!r}")
            flat[head] = typed_value(FitConfig, head, value, "FitConfig", key, text=True)
    for head, sub in nested.items():
        flat[head] = replace(getattr(config, head), **sub)
    return replace(config, **flat)


def preset(name: str = "cpu", **overrides) -> FitConfig:
    """A named configuration.

    - "paper": the paper's architecture and schedules (3000 steps per window,
      8 x 256 refinement MLP); meant for a GPU.
    - "cpu": sized for a 2-core CPU: no refinement MLP (the per-frame hand
      pose correction does its job: in 300 steps a 4 x 64 MLP with the
      paper's encodings lowered the contact F1 on every benchmark capture,
      3 seeds each; `use_refine=true` brings it back), 3 surfels per face
      (the procedural hand has 2336 faces against MANO's 1538, so this is
      the paper's surfel density per hand: 7k against 7.7k), and one torch
      thread: the numba kernel is the parallel part, and torch's thread
      pool spends more time waking threads for the many small tensor ops
      than it saves (6x slower per step with 2 threads on a loaded 2-core
      machine, bench/fit_step.py).
      Steps: 500 of one camera each, densifying at steps 170 and 340. A
      step's cost is mostly fixed (posing, projection, losses), so more
      steps of one camera each take about the time of 300 steps of two,
      and every frame's pose corrections get 42 updates instead of 25. On
      the benchmark's sphere, mug and handover (one fit each) the held-out
      PSNR went from 27.68 / 26.38 / 27.63 dB (300 steps of two cameras,
      densifying at 100 and 200) to 29.13 / 27.59 / 28.58 dB in the same
      time, with fewer surfels. The opacity rate is lowered with the
      longer run (`lr.opacities` 0.03 instead of 0.05), or the visible
      hand surfels' median opacity fell below 0.5 (0.40 / 0.47 / 0.46);
      with it the sphere scored 28.64 dB at 0.62, the mug 27.74 dB at 0.68
      and the handover 28.57 dB at 0.68. 400 steps of one camera densifying at 100, 200 and 300 gave
      26.40 dB on the mug (20k surfels), and changing the rates of the old
      schedule did not help either (mug: all of them doubled 25.21 dB,
      decayed tenfold over the fit 23.36 dB, colours 4x 26.33 dB).
    - "tiny": seconds-long fits for tests and smoke runs.
    """
    if name == "paper":
        cfg = FitConfig(preset="paper")
    elif name == "cpu":
        cfg = FitConfig(
            preset="cpu",
            iterations=500,
            surfels_per_face=3,
            threads=1,
            use_refine=False,
            refine=RefineConfig.preset("cpu"),
            cameras_per_step=1,
            lr=LearningRates(opacities=0.03),
            density=DensityConfig(refine_start_iter=170, refine_stop_iter=10**9, refine_every=170,
                                  reset_every=10**9),
        )
    elif name == "tiny":  # the cpu preset, shrunk
        cfg = apply_overrides(preset("cpu"), {
            "preset": "tiny", "iterations": 30, "surfels_per_face": 1, "object_surfels": 300, "log_every": 5,
            "density.refine_start_iter": 10, "density.refine_every": 10,
        })
    else:
        raise ConfigError(f"preset: unknown preset {name!r}, expected one of {PRESETS}")
    return apply_overrides(cfg, overrides) if overrides else cfg


PRESETS = ("paper", "cpu", "tiny")
VERTEX_VALUES = ("faces", "corners")
BACKGROUND_MODELS = ("solid", "images")
FRAME_ORDERS = ("cycle", "random")

__all__ = ["DensityConfig", "FitConfig", "LearningRates", "MAX_ITERATIONS", "PRESETS", "SEED_LIMIT", "apply_overrides",
           "preset"]
