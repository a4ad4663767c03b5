"""Scene / calibration config: one TOML file per experiment.

The scene says what is there (walls, friction, polariscope, image layout,
size classes) and carries the calibration (metres per pixel, fringe value).
It is validated on load — a wrong or missing value is a one-line
:class:`ConfigError` naming the key and the file — and written into every
output (:meth:`Scene.to_toml`).

Example (every key; those with a default may be left out)::

    [scene]
    name = "biax-run-12"
    meters_per_pixel = 1.0e-4   # m/px
    polariscope = "dark"        # "dark" | "bright" (circular) | "plane-dark" | "plane-bright"
    walls = true                # straight walls bound the packing
    periodic = false            # periodic cell (simulations only)
    friction = 0.5              # μ; 0 means frictionless (solve f_n only)
    shear = false               # pure-shear state (principal-frame analysis)
    expected_grains = 120       # optional: a check on detection, not a tuning knob

    [material]
    fringe_value = 200.0        # f_σ = λ/C, N/m
    thickness = 3.0e-3          # m

    [images]
    layout = "rgb"              # "rgb": one image, channels below; "pair": two images;
                                # "single": one image holds disks and fringes
    particle_channel = "red"    # rgb only: the unpolarized (disk) channel
    fringe_channel = "green"    # rgb only: the polarized (fringe) channel
    channel = "green"           # single only: the channel of a colour image (grey: as is)
    polarized_pattern = "*_pol.*"      # pair only: glob of the fringe images
    unpolarized_pattern = "*_unpol.*"  # pair only: glob of the disk images
    blur_px = 0.7               # camera's Gaussian blur sigma (px), used by the fit model

    [[size_classes]]            # at least one
    name = "small"
    radius_px = 30.0

    [[size_classes]]
    name = "large"
    radius_px = 42.0

    [walls]                     # optional wall positions (px); detected when absent
    left = 12.0
    right = 1010.0
    top = 8.0
    bottom = 1000.0

    [solve]
    preset = "balanced"         # "fast" | "balanced" | "accurate"
    radius_fit_px = 1.0         # half range of the frame's radius-offset fit; 0: radii as detected
    # optional: each replaces the preset's value (photoforce.solve.SolveOptions, defaults shown)
    misfit = 0.06               # poor-fit limit of a lone grain (RMS misfit / gain)
    misfit_noise = 3.0          # a frame's limit: this × its median misfit ...
    misfit_floor = 0.02         # ... at least this ...
    misfit_max = 0.25           # ... and at most this beyond the image's noise (in quadrature)
    max_saturated = 0.25        # largest share of clipped pixels a fitted grain may have
    max_cond = 1.0e6            # condition number above which a fit is ill_conditioned
    disagreement = 0.05         # a grain is flagged disagrees where two of its contacts' two
    disagreement_spread = 3.0   #   sides differ by over this and this × the frame's median
    min_pixels = 20             # fewest fitted pixels of a grain
    rescue_rounds = 2           # rescue work of a poor fit (0: none)
    rescue_keep = 2             # starts the rescue fits per stage
    network_rounds = 2          # refits of poor fits from their neighbours' forces
    rim_px = 1.5                # rim band left out of the fit (px)
    contact_px = 3.0            # contact discs left out: radius max(contact_px,
    contact_frac = 0.1          #   contact_frac × r) (px)
    balance_weight = 0.02       # weight of the force and torque balance rows
    oversample = 2              # sub-pixel samples per axis of the final fit
    stride = 1                  # fit every stride-th pixel row and column ...
    max_pixels = 6000           # ... raised until at most this many pixels are fitted
    max_iter = 30               # LM iterations per start
    ftol = 1.0e-7               # relative cost decrease that ends an LM run
    coarse_ftol = 1.0e-3        # the same for the pixel-centre fit before the polish
    coarse_stride = 2           # the pixel-centre fit's stride over the fitted pixels
    restarts = 1                # starts screened (the start, then minima of a scale scan)
    screen_iter = 6             # LM iterations of a screening run
    scan = 20                   # scale scan resolution: 4 scan // 3 + 1 levels over ±25 %
    start_levels = 24           # uniform loads scanned for the gradient-map start
    start_keep = 1              # the gradient-map fit runs from this many of them
    start_iter = 20             # LM iterations of a gradient-map fit ...
    start_ftol = 1.0e-3         # ... and its relative cost tolerance
    response = "auto"           # model terms: "auto" (where the frame asks for it) | "on" | "off"
    blur = "auto"               #   camera response γ, blur σ fitted to the frame,
    bandwidth = "auto"          #   spectral bandwidth, contact width,
    contact_width = "auto"      #   dark-field leak (disk floor above the gaps),
    leak = "auto"               #   per-grain illumination gradient,
    illumination = "auto"       #   per-grain residual birefringence
    residual = "auto"
    gamma = 2.2                 # the camera's response exponent when known (then not fitted)

    [detect]                    # detection and contact thresholds (DetectOptions; defaults shown)
    edge_sigma = 5.0            # an edge: smoothed gradient >= edge_sigma x the noise (of the
                                #   smoothed gradient, in both layouts) ...
    edge_contrast = 0.02        # ... and >= this fraction of the disk/gap step, per px
    min_votes = 0.25            # a centre candidate holds this fraction of a full rim's votes
    min_coverage = 0.3          # share of a disk's in-image rays that must see its rim
    max_residual = 0.04         # RMS rim residual, fraction of the smallest radius
    rim_low = 0.25              # single layout: rims sought where a ray falls this far from
                                #   the gap to the disk level, then at the half level
    consensus_px = 1.0          # single layout: rim points within this (px; 1 % of r if more)
                                #   of the consensus circle agree with it
    contact_sigma = 3.0         # a lit pixel departs from its grain's unloaded level by
    contact_level = 0.05        #   >= contact_sigma x (the noise; the flattest grains'
                                #   texture up to contact_level x the fringe amplitude)
    contact_share = 0.5         # a contact side is loaded when this share of its square is lit
    unloaded_quantile = 0.05    # a grain's unloaded level: this quantile of its local means
                                #   (from the dark end in dark field, the bright end otherwise)
    flat_quantile = 0.1         # the flattest grains (this quantile of their spreads) set the
                                #   texture
    washed = 0.25               # a grain this share of the fringe amplitude off the field's
                                #   unloaded level is washed out (judged against the field's)
    gap_sigma = 4.0             # a pair's rim gap is at most touching + gap_sigma spreads
    tolerance = 0.04            # candidate gap beyond touching, fraction of the smallest radius
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from photoforce.errors import InputError
from photoforce.photoelastic import POLARISCOPES

CHANNELS = ("red", "green", "blue")
MAX_FRICTION = 10.0  # μ above this is no friction coefficient of a granular material
MAX_RADIUS_PX = 1.0e5  # px: a disk larger than any camera's image side
PRESETS = ("fast", "balanced", "accurate")
TERM_SWITCHES = ("auto", "on", "off")
#: [solve] keys that replace the preset's value of the SolveOptions field of the same name:
#: name → (type, lowest, highest) (inclusive; None: unbounded); the model-term switches take
#: one of TERM_SWITCHES, ``gamma`` a positive number.
SOLVE_NUMBERS = {
    "misfit": (float, 1e-6, 1.0),
    "misfit_noise": (float, 1.0, None),
    "misfit_floor": (float, 0.0, 1.0),
    "misfit_max": (float, 1e-6, 1.0),
    "max_saturated": (float, 0.0, 1.0),
    "max_cond": (float, 1.0, None),
    "disagreement": (float, 0.0, None),
    "disagreement_spread": (float, 1.0, None),
    "min_pixels": (int, 1, None),
    "rescue_rounds": (int, 0, None),
    "rescue_keep": (int, 1, None),
    "network_rounds": (int, 0, None),
    "rim_px": (float, 0.0, None),
    "contact_px": (float, 0.0, None),
    "contact_frac": (float, 0.0, 0.5),
    "balance_weight": (float, 0.0, None),
    "oversample": (int, 1, 8),
    "stride": (int, 1, None),
    "max_pixels": (int, 1, None),
    "max_iter": (int, 1, None),
    "ftol": (float, 0.0, 1.0),
    "coarse_ftol": (float, 0.0, 1.0),
    "coarse_stride": (int, 1, None),
    "restarts": (int, 1, None),
    "screen_iter": (int, 1, None),
    "scan": (int, 1, None),
    "start_levels": (int, 1, None),
    "start_keep": (int, 1, None),
    "start_iter": (int, 1, None),
    "start_ftol": (float, 0.0, 1.0),
}
SOLVE_TERMS = ("response", "blur", "bandwidth", "contact_width", "leak", "illumination",
               "residual")
MAX_GAMMA = 10.0  # a response exponent beyond this is no camera's
LAYOUTS = ("rgb", "pair", "single")


class ConfigError(InputError):
    """A config value that is wrong or missing; the message names the file and key."""


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing or malformed file is a one-line ConfigError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({' '.join(str(exc).split())})") from None


def toml_key(key: str) -> str:
    """A key as TOML writes it: bare when it can be, else quoted (one printable line)."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


class TableReader:
    """Typed access to one table of a TOML document, with errors naming file and key."""

    def __init__(self, table: dict[str, Any], prefix: str, source: str):
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{prefix}] must be a table")
        self.table, self.prefix, self.source = table, prefix, source
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        key = toml_key(key)
        return f"{self.prefix}.{key}" if self.prefix else key

    def fail(self, key: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self._key(key)} {problem}")

    def get(self, key: str, kind: type | tuple, default: Any = dataclasses.MISSING) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is dataclasses.MISSING:
                raise self.fail(key, "is missing")
            return default
        value = self.table[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if bool not in kinds and isinstance(value, bool) or not isinstance(value, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise self.fail(key, f"must be {names}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value!r}")
        if isinstance(value, str) and any(ord(ch) < 32 or ord(ch) == 127 for ch in value):
            raise self.fail(key, f"must not contain control characters (newline, tab…), "
                                 f"got {value!r}")
        return value

    def at_most(self, key: str, value: float, limit: float, why: str) -> float:
        """``value`` of ``key`` if ≤ ``limit``, else a ConfigError saying ``why``."""
        if value > limit:
            raise self.fail(key, f"must be <= {limit:g} ({why}), got {value!r}")
        return value

    def positive(self, key: str, default: Any = dataclasses.MISSING) -> float:
        value = self.get(key, float, default)
        if value is not None and not value > 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        return value

    def choice(self, key: str, options: tuple[str, ...], default: Any = dataclasses.MISSING):
        value = self.get(key, str, default)
        if value not in options:
            raise self.fail(key, f"must be one of {', '.join(options)}, got {value!r}")
        return value

    def no_unknown(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise self.fail(unknown[0], "is not a known key")


@dataclass(frozen=True)
class SizeClass:
    """One grain size class: its name and nominal radius in pixels."""

    name: str
    radius_px: float


@dataclass(frozen=True)
class DetectOptions:
    """Thresholds of detection and the contact test (``[detect]``), each a ratio to
    something the image measures itself (noise, contrast, fringe amplitude, radius).

    edge_sigma, edge_contrast: an edge pixel's smoothed gradient (1/px) is at least
    ``edge_contrast`` × the disk/gap step and ``edge_sigma`` × the noise of the smoothed
    gradient (the pixel noise carried through the smoothing and Sobel filters), in both
    layouts;
    min_votes: a centre candidate holds this fraction of a full rim's votes;
    min_coverage: share of a disk's in-image rays that see its rim; max_residual:
    RMS rim residual, fraction of the smallest radius; rim_low, consensus_px (single
    layout, ``photoforce.detect.rims``): rim candidates where a ray falls ``rim_low`` of
    the way from the gap to the disk level, and the consensus circle's inlier distance
    (px; 1 % of the radius where that is more). contact_sigma, contact_level:
    a pixel is lit when its local mean departs from its grain's unloaded level by at
    least ``contact_sigma`` × the noise and ``contact_sigma`` × the texture of the
    flattest grains, that at most ``contact_level`` × the frame's fringe amplitude
    (``photoforce.contacts.lit_levels``); contact_share: a contact side is loaded when
    that share of its evidence square is lit; unloaded_quantile, flat_quantile, washed:
    a grain's unloaded level is that quantile of its local means, the flattest grains
    (``flat_quantile`` of the grains' spreads) set the texture, and a grain ``washed``
    × the amplitude off the field's unloaded level is washed out; gap_sigma: a pair's rim
    gap is at most the touching gap plus ``gap_sigma`` robust spreads; tolerance:
    candidate gap beyond touching, fraction of the smallest radius.
    """

    edge_sigma: float = 5.0
    edge_contrast: float = 0.02
    min_votes: float = 0.25
    min_coverage: float = 0.3
    max_residual: float = 0.04
    rim_low: float = 0.25
    consensus_px: float = 1.0
    contact_sigma: float = 3.0
    contact_level: float = 0.05
    contact_share: float = 0.5
    unloaded_quantile: float = 0.05
    flat_quantile: float = 0.1
    washed: float = 0.25
    gap_sigma: float = 4.0
    tolerance: float = 0.04


SHARES = ("edge_contrast", "min_votes", "min_coverage", "max_residual", "rim_low",
          "contact_level", "contact_share", "unloaded_quantile", "flat_quantile", "washed",
          "tolerance")  # DetectOptions fields that are fractions (<= 1)


def _detect_options(table: dict[str, Any], source: str) -> DetectOptions:
    """DetectOptions from a ``[detect]`` table: every key optional, each > 0 (shares ≤ 1)."""
    reader = TableReader(table, "detect", source)
    values = {}
    for f in dataclasses.fields(DetectOptions):
        value = reader.positive(f.name, f.default)
        if f.name in SHARES:
            reader.at_most(f.name, value, 1.0, "a fraction")
        values[f.name] = value
    reader.no_unknown()
    return DetectOptions(**values)


@dataclass(frozen=True)
class Scene:
    """Calibration and choices of one experiment (or synthetic scene); SI units."""

    meters_per_pixel: float
    fringe_value: float
    size_classes: tuple[SizeClass, ...]
    name: str = "scene"
    polariscope: str = "dark"
    walls: bool = True
    periodic: bool = False
    friction: float = 0.0
    shear: bool = False
    expected_grains: int | None = None
    thickness: float = 3.0e-3
    layout: str = "rgb"
    particle_channel: str = "red"
    fringe_channel: str = "green"
    channel: str = "green"
    polarized_pattern: str = "*_pol.*"
    unpolarized_pattern: str = "*_unpol.*"
    blur_px: float = 0.0
    same_size: bool = False
    wall_positions_px: dict[str, float] = field(default_factory=dict)
    preset: str = "balanced"
    radius_fit_px: float = 1.0
    solve_settings: dict[str, Any] = field(default_factory=dict)
    detect: DetectOptions = field(default_factory=DetectOptions)
    source: str = "<in memory>"

    @property
    def frictionless(self) -> bool:
        return self.friction == 0.0

    @property
    def radii_px(self) -> tuple[float, ...]:
        return tuple(c.radius_px for c in self.size_classes)

    def to_dict(self) -> dict[str, Any]:
        """The scene as the nested dict of its TOML file."""
        doc: dict[str, Any] = {
            "scene": {
                "name": self.name,
                "meters_per_pixel": self.meters_per_pixel,
                "polariscope": self.polariscope,
                "walls": self.walls,
                "periodic": self.periodic,
                "friction": self.friction,
                "shear": self.shear,
            },
            "material": {"fringe_value": self.fringe_value, "thickness": self.thickness},
            "images": {"layout": self.layout, "blur_px": self.blur_px,
                       "same_size": self.same_size},
            "size_classes": [{"name": c.name, "radius_px": c.radius_px} for c in self.size_classes],
            "solve": {"preset": self.preset, "radius_fit_px": self.radius_fit_px,
                      **self.solve_settings},
            "detect": dataclasses.asdict(self.detect),
        }
        if self.expected_grains is not None:
            doc["scene"]["expected_grains"] = self.expected_grains
        if self.layout == "rgb":
            doc["images"].update(
                particle_channel=self.particle_channel, fringe_channel=self.fringe_channel
            )
        elif self.layout == "single":
            doc["images"]["channel"] = self.channel
        else:
            doc["images"].update(
                polarized_pattern=self.polarized_pattern,
                unpolarized_pattern=self.unpolarized_pattern,
            )
        if self.wall_positions_px:
            doc["walls"] = dict(self.wall_positions_px)
        return doc

    def to_toml(self) -> str:
        """The scene as TOML text, loadable by :func:`load_scene`."""
        return dumps_toml(self.to_dict())

    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)


def scene_from_dict(doc: dict[str, Any], source: str = "<in memory>") -> Scene:
    """Build and validate a Scene from a parsed TOML document."""
    allowed = {"scene", "material", "images", "size_classes", "walls", "solve", "detect"}
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise ConfigError(f"{source}: [{toml_key(str(unknown[0]))}] is not a known table")
    if "scene" not in doc:
        raise ConfigError(f"{source}: [scene] is missing")
    s = TableReader(doc["scene"], "scene", source)
    m = TableReader(doc.get("material", {}), "material", source)
    im = TableReader(doc.get("images", {}), "images", source)
    so = TableReader(doc.get("solve", {}), "solve", source)

    friction = s.get("friction", float, 0.0)
    if friction < 0:
        raise s.fail("friction", f"must be >= 0, got {friction!r}")
    expected = s.get("expected_grains", int, None)
    if expected is not None and expected <= 0:
        raise s.fail("expected_grains", f"must be a positive integer, got {expected!r}")
    layout = im.choice("layout", LAYOUTS, "rgb")
    particle = im.choice("particle_channel", CHANNELS, "red")
    fringe = im.choice("fringe_channel", CHANNELS, "green")
    if layout == "rgb" and particle == fringe:
        raise im.fail("fringe_channel", f"must differ from particle_channel ({particle!r})")
    radius_fit = so.get("radius_fit_px", float, 1.0)
    if radius_fit < 0:
        raise so.fail("radius_fit_px", f"must be >= 0, got {radius_fit!r}")
    blur = im.get("blur_px", float, 0.0)
    if blur < 0:
        raise im.fail("blur_px", f"must be >= 0, got {blur!r}")
    if friction > MAX_FRICTION:
        raise s.fail("friction", f"must be <= {MAX_FRICTION:g} (a friction coefficient), "
                                 f"got {friction!r}")
    periodic = s.get("periodic", bool, False)
    walls = s.get("walls", bool, not periodic)
    if periodic and walls:
        raise s.fail("walls", "cannot be true in a periodic scene")

    raw_classes = doc.get("size_classes")
    if not isinstance(raw_classes, list) or not raw_classes:
        raise ConfigError(f"{source}: [[size_classes]] is missing (give at least one)")
    classes = []
    for k, table in enumerate(raw_classes):
        c = TableReader(table, f"size_classes[{k}]", source)
        classes.append(SizeClass(c.get("name", str), c.positive("radius_px")))
        c.no_unknown()
    names = [c.name for c in classes]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: size_classes names must be unique, got {names}")
    for k, c in enumerate(classes):
        if c.radius_px > MAX_RADIUS_PX:
            raise ConfigError(f"{source}: size_classes[{k}].radius_px must be <= "
                              f"{MAX_RADIUS_PX:g} px (an image side), got {c.radius_px!r}")
    smallest = min(c.radius_px for c in classes)
    im.at_most("blur_px", blur, 0.5 * smallest, "half the smallest radius: a blur wider "
               "than that leaves no fringes to fit")
    so.at_most("radius_fit_px", radius_fit, 0.25 * smallest, "a quarter of the smallest radius")

    wall_positions: dict[str, float] = {}
    if "walls" in doc:
        w = TableReader(doc["walls"], "walls", source)
        for key in ("left", "right", "top", "bottom"):
            value = w.get(key, float, None)
            if value is not None:
                wall_positions[key] = value
        w.no_unknown()

    scene = Scene(
        name=s.get("name", str, "scene"),
        meters_per_pixel=s.positive("meters_per_pixel"),
        polariscope=s.choice("polariscope", POLARISCOPES, "dark"),
        walls=walls,
        periodic=periodic,
        friction=friction,
        shear=s.get("shear", bool, False),
        expected_grains=expected,
        fringe_value=m.positive("fringe_value"),
        thickness=m.positive("thickness", 3.0e-3),
        layout=layout,
        particle_channel=particle,
        fringe_channel=fringe,
        channel=im.choice("channel", CHANNELS, "green"),
        polarized_pattern=im.get("polarized_pattern", str, "*_pol.*"),
        unpolarized_pattern=im.get("unpolarized_pattern", str, "*_unpol.*"),
        blur_px=blur,
        same_size=im.get("same_size", bool, False),
        size_classes=tuple(classes),
        wall_positions_px=wall_positions,
        preset=so.choice("preset", PRESETS, "balanced"),
        radius_fit_px=radius_fit,
        solve_settings=_solve_settings(so),
        detect=_detect_options(doc.get("detect", {}), source),
        source=source,
    )
    for reader in (s, m, im, so):
        reader.no_unknown()
    return scene


def _solve_settings(so: TableReader) -> dict[str, Any]:
    """The [solve] keys given beyond ``preset`` and ``radius_fit_px``, checked
    (:data:`SOLVE_NUMBERS`, :data:`SOLVE_TERMS`, ``gamma``)."""
    out: dict[str, Any] = {}
    for key, (kind, lowest, highest) in SOLVE_NUMBERS.items():
        value = so.get(key, kind, None)
        if value is None:
            continue
        if value < lowest or highest is not None and value > highest:
            span = f">= {lowest:g}" if highest is None else f"in [{lowest:g}, {highest:g}]"
            raise so.fail(key, f"must be {span}, got {value!r}")
        out[key] = value
    for key in SOLVE_TERMS:
        value = so.choice(key, TERM_SWITCHES, None) if key in so.table else None
        if value is not None:
            out[key] = value
    gamma = so.positive("gamma", None)
    if gamma is not None:
        out["gamma"] = so.at_most("gamma", gamma, MAX_GAMMA, "a camera's response exponent")
    if out.get("misfit_floor", 0.0) > out.get("misfit_max", math.inf):
        raise so.fail("misfit_floor", f"must be <= misfit_max ({out['misfit_max']:g}), "
                                      f"got {out['misfit_floor']!r}")
    return out


def load_scene(path: str | Path) -> Scene:
    """Load and validate a scene TOML file (see module docstring for the format)."""
    return scene_from_dict(load_toml(path), source=str(path))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        # JSON's escapes are TOML's basic-string escapes; TOML also forbids a raw DEL
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def dumps_toml(doc: dict[str, Any]) -> str:
    """Write a nested dict (tables, arrays of tables, scalars, lists) as TOML text."""
    lines: list[str] = []
    top = {k: v for k, v in doc.items() if not isinstance(v, dict | list) or _is_plain_list(v)}
    for key, value in top.items():
        lines.append(f"{key} = {_toml_value(value)}")
    for key, value in doc.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and not _is_plain_list(value):
            for item in value:
                lines += ["", f"[[{key}]]"]
                lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_plain_list(value: Any) -> bool:
    return isinstance(value, list | tuple) and not any(isinstance(v, dict) for v in value)
