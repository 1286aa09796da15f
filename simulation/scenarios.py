"""Named scenarios reproducing the paper's experiments, with ground truth; MRD output.

``spheres-*``: five 0.5 mm steel markers in a cross in an agarose phantom (coronal plane), stationary,
moved along B0 (feet-head) at up to 40 mm/s, rocked in the coronal plane, or moved and rotated with abrupt
velocity changes. ``needle-*``: a 20 G titanium/nitinol needle in tissue, stationary, or inserted and retracted
along B0 or at 45 degrees to it. ``dualplane-needle``: an oblique needle with coronal and sagittal frames interleaved.
``needle-insertion``: a 20 G needle with mandrin advanced at 2 mm/s for 60 s, 15 degrees out of the coronal plane and
slowly bending out of the sagittal one, with 10 mm feet-head breathing at 0.25 Hz on top; coronal and sagittal
frames interleaved. It leaves both initial slabs: the scenario of automatic slice tracking.
``spheres-mismatch-*``: spheres-stationary at SNR 25 with one property of the devices or the background further
from what the template assumes (:data:`MISMATCHES`); ``spheres-mismatch-none`` is their reference.
Geometry scales with the header's FOV so a small test header keeps the object in view.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from smarttrack.forward.devices import DeviceModel, make_device
from smarttrack.forward.spins import SimulationGrid
from smarttrack.forward.timing import GAMMA_BAR_HZ_PER_T
from smarttrack.protocol.messages import CORONAL, SAGITTAL, PlaneGeometry, ReadoutLine, SequenceHeader

from .motion import RigidMotion, bending_insertion, insertion_path
from .phantom import Background, CoilModel, Ellipsoid, FieldModel, Phantom
from .sequence import paper_header
from .stream import DeviceTrack, StreamSimulator

__all__ = [
    "MISMATCHES",
    "MISMATCH_SNR",
    "SCENARIOS",
    "Mismatch",
    "Scenario",
    "GroundTruth",
    "FrameTruth",
    "make_scenario",
    "mismatch_field",
    "write_mrd",
]

DEFAULT_SNR = 40.0
MISMATCH_SNR = 25.0  # the mismatch scenarios' default: a new user's stream, not the goals' SNR 40


@dataclass(frozen=True)
class FrameTruth:
    """Device positions at the mid-time of one undersampled frame of one plane."""

    measurement_uid: str
    plane: int
    frame: int  # idx.repetition within the plane
    time_s: float
    position_mm: np.ndarray  # (n_devices, 3) scanner
    plane_mm: np.ndarray  # (n_devices, 2) (u, v) from the plane's FOV centre
    # The plane the frame was acquired in, when the stream recorded it (a moving plane); None: the header's.
    geometry: PlaneGeometry | None = None

    def to_record(self) -> dict:
        extra = {} if self.geometry is None else {"plane_geometry": _geometry_record(self.geometry)}
        return {
            "measurement_uid": self.measurement_uid,
            "plane": self.plane,
            "frame": self.frame,
            "time_s": self.time_s,
            "devices": [
                {"id": i, "position_mm": [float(v) for v in p], "plane_mm": [float(v) for v in q]}
                for i, (p, q) in enumerate(zip(self.position_mm, self.plane_mm, strict=True))
            ],
            **extra,
        }


def _geometry_record(g: PlaneGeometry) -> dict:
    return {
        "position_mm": list(g.position_mm),
        "read_dir": list(g.read_dir),
        "phase_dir": list(g.phase_dir),
        "slice_dir": list(g.slice_dir),
    }


def _geometry_of(r: dict | None) -> PlaneGeometry | None:
    if r is None:
        return None
    vec = {k: tuple(float(v) for v in r[k]) for k in ("position_mm", "read_dir", "phase_dir", "slice_dir")}
    return PlaneGeometry(**vec)  # type: ignore[arg-type]


@dataclass
class GroundTruth:
    """Per-frame truth and, for a live scenario, the exact position at any time."""

    frames: list[FrameTruth]
    position_fn: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def position_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Device origins at ``t_s``: ``(n_devices, 3)`` for a scalar, ``(n_t, n_devices, 3)`` for an array.

        A loaded truth file interpolates linearly between its frame times.
        """
        scalar = np.ndim(t_s) == 0
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if self.position_fn is not None:
            out = self.position_fn(t)
        else:
            if not self.frames:
                raise ValueError("ground truth has no frames")
            order = sorted(self.frames, key=lambda f: f.time_s)
            ft = np.array([f.time_s for f in order])
            fp = np.stack([f.position_mm for f in order])  # (F, n, 3)
            out = np.stack([[np.interp(t, ft, fp[:, d, c]) for c in range(3)] for d in range(fp.shape[1])])
            out = np.moveaxis(out, -1, 0)  # (n_t, n_dev, 3)
        return out[0] if scalar else out

    def frame(self, plane: int, frame: int) -> FrameTruth:
        for f in self.frames:
            if f.plane == plane and f.frame == frame:
                return f
        raise KeyError(f"no truth for plane {plane} frame {frame}")

    def to_jsonl(self) -> str:
        return "".join(json.dumps(f.to_record()) + "\n" for f in self.frames)

    def save(self, path: str | os.PathLike) -> Path:
        """JSON lines, one record per frame (measurement_uid, plane, frame, time_s, devices)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.to_jsonl())
        return path

    @classmethod
    def from_jsonl(cls, text: str, source: str = "truth") -> GroundTruth:
        frames = []
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
                devs = sorted(r["devices"], key=lambda d: d["id"])
                frames.append(
                    FrameTruth(
                        measurement_uid=str(r["measurement_uid"]),
                        plane=int(r["plane"]),
                        frame=int(r["frame"]),
                        time_s=float(r["time_s"]),
                        position_mm=np.array([d["position_mm"] for d in devs], dtype=np.float64).reshape(-1, 3),
                        plane_mm=np.array([d["plane_mm"] for d in devs], dtype=np.float64).reshape(-1, 2),
                        geometry=_geometry_of(r.get("plane_geometry")),
                    )
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{source} line {n}: not a truth record ({exc})") from None
        return cls(frames)

    @classmethod
    def load(cls, path: str | os.PathLike) -> GroundTruth:
        path = Path(path)
        return cls.from_jsonl(path.read_text(), str(path))


@dataclass
class Scenario:
    """A simulated measurement: header, what to track, the line stream and its ground truth."""

    name: str
    header: SequenceHeader
    device: DeviceModel  # what the tracker must look for
    n_devices: int
    n_frames: int
    simulator: StreamSimulator
    truth: GroundTruth

    def lines(self) -> Iterator[tuple[float, ReadoutLine]]:
        """``(acquisition_time_s since measurement start, line)`` in acquisition order."""
        return self.simulator.lines()

    def position_at(self, t_s: float | np.ndarray) -> np.ndarray:
        return self.truth.position_at(t_s)

    @property
    def duration_s(self) -> float:
        return self.simulator.duration_s


# -- scenario definitions --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Spec:
    build: Callable[..., tuple]  # (header, rng, duration_s) -> (phantom, motion, tracks, device[, FieldModel])
    planes: tuple
    n_frames: int
    snr: float = DEFAULT_SNR
    spheres: bool = False  # build takes a Mismatch (make_scenario's ``mismatch``)


SCENARIOS: dict[str, _Spec] = {}


def _register(name: str, planes: tuple, n_frames: int, snr: float = DEFAULT_SNR):
    def deco(fn):
        SCENARIOS[name] = _Spec(fn, planes, n_frames, snr)
        return fn

    return deco


def _agarose(fov: float) -> Phantom:
    """Cylindrical agarose phantom (as an ellipsoid) with two landmarks that fix its orientation."""
    return Phantom(
        (
            Ellipsoid((0.0, 0.0, 0.0), (0.26 * fov, 0.2 * fov, 0.34 * fov), 1.0, 35.0),
            Ellipsoid((0.12 * fov, 0.0, 0.2 * fov), (0.05 * fov, 0.05 * fov, 0.07 * fov), -0.5, 35.0),
            Ellipsoid((-0.1 * fov, 0.0, -0.18 * fov), (0.04 * fov, 0.04 * fov, 0.04 * fov), 0.6, 50.0),
        )
    )


def _tissue(fov: float) -> Phantom:
    """Ex-vivo tissue block: muscle, a brighter fatty layer, an oblique darker structure."""
    c, s = np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30))
    tilt = ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))
    return Phantom(
        (
            Ellipsoid((0.0, 0.0, 0.0), (0.3 * fov, 0.25 * fov, 0.38 * fov), 0.8, 28.0),
            Ellipsoid((0.2 * fov, 0.0, 0.0), (0.06 * fov, 0.2 * fov, 0.3 * fov), 0.5, 45.0),
            Ellipsoid((-0.14 * fov, 0.0, 0.12 * fov), (0.02 * fov, 0.2 * fov, 0.08 * fov), -0.4, 28.0, tilt),
        )
    )


def _markers(fov: float, rng: np.random.Generator) -> np.ndarray:
    """Five markers in a cross (phantom frame), off the pixel grid and a little off the slice centre."""
    arm = min(20.0, 0.2 * fov)
    base = np.array([[0, 0, 0], [arm, 0, 0], [-arm, 0, 0], [0, 0, arm], [0, 0, -arm]], dtype=np.float64)
    base += np.array([1.3, 0.0, -2.1])
    jitter = rng.uniform(-0.4, 0.4, (5, 3)) * np.array([1.0, 2.0, 1.0])
    return base + jitter


def _sphere_tracks(
    points: np.ndarray,
    motion: RigidMotion,
    rng: np.random.Generator,
    radius_scale: float = 1.0,
    chi_scale: float = 1.0,
) -> list[DeviceTrack]:
    # The real markers are not the tracker's model: 5000 ppm is the paper's estimate, and ball sizes vary.
    tracks = []
    for j in range(len(points)):
        model = make_device(
            "sphere",
            radius_mm=0.25 * radius_scale * rng.uniform(0.96, 1.04),
            delta_chi_ppm=chi_scale * rng.uniform(4500.0, 5500.0),
        )
        tracks.append(DeviceTrack(model, (lambda t, j=j: motion.apply(points[j : j + 1], t)[:, 0])))
    return tracks


@dataclass(frozen=True)
class Mismatch:
    """How a mismatch scenario's spheres and background differ from spheres-stationary's (and so from the
    template: a 0.25 mm sphere of 5000 ppm in a uniform background of T2* 30 ms, on resonance).

    ``radius_scale`` / ``chi_scale`` multiply every sphere's radius / susceptibility (each keeps its +-4 % /
    4500-5500 ppm spread); ``f0_hz``: the background's off-resonance at the plane centre (default 12 Hz);
    ``gradient_ppm_per_cm``: the B0 gradient's magnitude, along the default gradient's direction (default
    0.15 Hz/mm = 0.023 ppm/cm at 1.5 T); ``t2star_ms``: the T2* of every phantom compartment (default 35 and
    50 ms); ``slab_offset_mm``: every sphere's centre this far from the slab centre (default within +-0.8 mm).
    None keeps spheres-stationary's value.
    """

    radius_scale: float = 1.0
    chi_scale: float = 1.0
    f0_hz: float | None = None
    gradient_ppm_per_cm: float | None = None
    t2star_ms: float | None = None
    slab_offset_mm: float | None = None
    what: str = "spheres-stationary at SNR 25"


MISMATCHES: dict[str, Mismatch] = {
    "none": Mismatch(),
    "radius-80": Mismatch(radius_scale=0.8, what="sphere radius -20 %"),
    "radius-120": Mismatch(radius_scale=1.2, what="sphere radius +20 %"),
    "chi-70": Mismatch(chi_scale=0.7, what="susceptibility -30 %"),
    "chi-130": Mismatch(chi_scale=1.3, what="susceptibility +30 %"),
    "b0-50hz": Mismatch(f0_hz=50.0, what="B0 offset 50 Hz"),
    "gradient-1ppm": Mismatch(gradient_ppm_per_cm=1.0, what="B0 gradient 1 ppm/cm"),
    "t2s-10": Mismatch(t2star_ms=10.0, what="T2* 10 ms"),
    "t2s-30": Mismatch(t2star_ms=30.0, what="T2* 30 ms"),
    "t2s-50": Mismatch(t2star_ms=50.0, what="T2* 50 ms"),
    "offslab-2mm": Mismatch(slab_offset_mm=2.0, what="spheres 2 mm off the slab centre"),
}


def mismatch_field(h: SequenceHeader, m: Mismatch) -> FieldModel:
    """The background off-resonance of mismatch ``m`` at ``h``'s field strength."""
    default = FieldModel()
    grad = np.asarray(default.gradient_hz_per_mm, dtype=np.float64)
    if m.gradient_ppm_per_cm is not None:
        hz_per_mm = m.gradient_ppm_per_cm * 1e-6 * GAMMA_BAR_HZ_PER_T * h.field_strength_t / 10.0
        grad = grad / np.linalg.norm(grad) * hz_per_mm
    return FieldModel(
        default.f0_hz if m.f0_hz is None else float(m.f0_hz), (float(grad[0]), float(grad[1]), float(grad[2]))
    )


def _spheres(h: SequenceHeader, rng, motion: RigidMotion, m: Mismatch) -> tuple:
    """The agarose phantom and five spheres moving by ``motion``, with mismatch ``m`` applied (the rng draws
    in the same order whatever ``m`` is, so every mismatch keeps the scenario's positions and noise)."""
    fov = h.fov_mm[0]
    phantom = _agarose(fov)
    if m.t2star_ms is not None:
        phantom = Phantom(
            tuple(dataclasses.replace(e, t2star_ms=m.t2star_ms) for e in phantom.ellipsoids), phantom.pivot_mm
        )
    points = _markers(fov, rng)
    if m.slab_offset_mm is not None:
        normal = np.asarray(h.planes[0].slice_dir, dtype=np.float64)
        centre = np.asarray(h.planes[0].position_mm, dtype=np.float64)
        points = points + np.outer(m.slab_offset_mm - (points - centre) @ normal, normal)
    tracks = _sphere_tracks(points, motion, rng, m.radius_scale, m.chi_scale)
    return phantom, motion, tracks, make_device("sphere"), mismatch_field(h, m)


def _spheres_motion(name: str, h: SequenceHeader, rng, duration_s: float) -> RigidMotion:
    fov = h.fov_mm[0]
    if name == "linear":  # 40 mm/s back and forth
        return RigidMotion.linear((0, 0, 1), min(15.0, 0.2 * fov), 40.0, period_s=20.0)
    if name == "rotate":  # 30 deg/s
        return RigidMotion.rotation((0, 1, 0), 30.0, 60.0, period_s=20.0)
    if name == "chaos":
        return RigidMotion.chaos(
            int(rng.integers(2**31)), duration_s, ((1, 0, 0), (0, 0, 1)), (0, 1, 0), bound_mm=min(15.0, 0.2 * fov)
        )
    return RigidMotion.stationary()


def _register_spheres(name: str, motion: str, n_frames: int, snr: float, fixed: Mismatch | None = None) -> None:
    def build(h: SequenceHeader, rng, duration_s, mismatch: Mismatch | None = None):
        if fixed is not None and mismatch is not None:
            raise ValueError(f"scenario {name!r} is a mismatch already; give the mismatch to spheres-{motion}")
        return _spheres(h, rng, _spheres_motion(motion, h, rng, duration_s), fixed or mismatch or MISMATCHES["none"])

    SCENARIOS[name] = _Spec(build, (CORONAL,), n_frames, snr, spheres=True)


_register_spheres("spheres-stationary", "stationary", 32, DEFAULT_SNR)
_register_spheres("spheres-linear", "linear", 300, DEFAULT_SNR)
_register_spheres("spheres-rotate", "rotate", 300, DEFAULT_SNR)
_register_spheres("spheres-chaos", "chaos", 300, DEFAULT_SNR)

for _key, _m in MISMATCHES.items():
    _register_spheres(f"spheres-mismatch-{_key}", "stationary", 32, MISMATCH_SNR, _m)


def _needle_scenario(h, rng, direction, tip0_frac, moving=True):
    fov = h.fov_mm[0]
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    needle = make_device("needle", direction=tuple(d))  # what the tracker knows
    # The real needle: its bevel turned by an unknown angle about the axis, susceptibilities within 5 %.
    e1 = np.asarray(needle.params["bevel_dir"])
    spin = rng.uniform(-np.pi, np.pi)
    bevel = np.cos(spin) * e1 + np.sin(spin) * np.cross(d, e1)
    true = make_device(
        "needle",
        direction=tuple(d),
        bevel_dir=tuple(bevel),
        cannula_ppm=190.0 * rng.uniform(0.95, 1.05),
        mandrin_ppm=600.0 * rng.uniform(0.95, 1.05),
    )
    depth = min(20.0, 0.25 * fov)
    tip0 = np.asarray(tip0_frac) * fov + rng.uniform(-0.4, 0.4, 3) * np.array([1.0, 0.5, 1.0]) - depth / 2 * d
    path = insertion_path(tip0, d, depth, peak_speed_mm_s=20.0 if moving else 0.0, period_s=16.0)
    return _tissue(fov), RigidMotion.stationary(), [DeviceTrack(true, path)], needle


@_register("needle-stationary", (CORONAL,), 32)
def _needle_stationary(h, rng, duration_s):
    return _needle_scenario(h, rng, (0.0, 0.0, 1.0), (-0.02, 0.002, 0.0), moving=False)


@_register("needle-straight", (CORONAL,), 300)
def _needle_straight(h, rng, duration_s):
    return _needle_scenario(h, rng, (0.0, 0.0, 1.0), (-0.02, 0.002, 0.0))


@_register("needle-45", (CORONAL,), 300)
def _needle_45(h, rng, duration_s):
    return _needle_scenario(h, rng, (np.sqrt(0.5), 0.0, np.sqrt(0.5)), (-0.02, 0.002, 0.0))


@_register("dualplane-needle", (CORONAL, SAGITTAL), 320)
def _dualplane(h, rng, duration_s):
    return _needle_scenario(h, rng, (0.3, 0.3, 1.0), (0.0, 0.0, 0.0))


# needle-insertion: the insertion and the breathing on top (issue's numbers: 20 G needle with mandrin).
INSERTION_SPEED_MM_S = 2.0
INSERTION_DURATION_S = 60.0
INSERTION_OUT_OF_PLANE_DEG = 15.0
INSERTION_BEND_RADIUS_MM = 800.0  # 120 mm of path deviate 9 mm (8.6 degrees): out of the sagittal slab too
BREATHING_AMPLITUDE_MM = 5.0  # 10 mm peak to peak, feet-head (z, B0)
BREATHING_HZ = 0.25


@_register("needle-insertion", (CORONAL, SAGITTAL), 600)
def _needle_insertion(h, rng, duration_s):
    fov = h.fov_mm[0]
    a = np.deg2rad(INSERTION_OUT_OF_PLANE_DEG)
    d = np.array([0.0, np.sin(a), np.cos(a)])  # in the sagittal plane, 15 degrees out of the coronal one
    needle = make_device("needle", direction=tuple(d))
    e1 = np.asarray(needle.params["bevel_dir"])
    spin = rng.uniform(-np.pi, np.pi)
    true = make_device(
        "needle",
        direction=tuple(d),
        bevel_dir=tuple(np.cos(spin) * e1 + np.sin(spin) * np.cross(d, e1)),
        cannula_ppm=190.0 * rng.uniform(0.95, 1.05),
        mandrin_ppm=600.0 * rng.uniform(0.95, 1.05),
    )
    # The tip starts in both slabs, a quarter FOV feet-wards, off the pixel grid.
    tip0 = np.array([0.0, 0.0, -0.24 * fov]) + rng.uniform(-0.4, 0.4, 3)
    tissue = RigidMotion.breathing((0.0, 0.0, 1.0), BREATHING_AMPLITUDE_MM, BREATHING_HZ)
    path = bending_insertion(
        tip0, d, (1.0, 0.0, 0.0), INSERTION_SPEED_MM_S, INSERTION_BEND_RADIUS_MM, INSERTION_DURATION_S, tissue
    )
    return _tissue(fov), tissue, [DeviceTrack(true, path)], needle


def _default_grid(name: str) -> SimulationGrid:
    # The stream's own lattice: coarser than the paper's template grid (speed), larger for needles so the
    # shaft shows beyond the tip.
    if "needle" in name:
        return SimulationGrid(spacing_mm=0.3, box_mm=(32.0, 32.0))
    return SimulationGrid(spacing_mm=0.25, box_mm=(25.0, 25.0))


def make_scenario(
    name: str,
    *,
    n_frames: int | None = None,
    seed: int = 0,
    header: SequenceHeader | None = None,
    snr: float | None = None,
    grid: SimulationGrid | None = None,
    background: Background | None = None,
    traj: bool = False,
    stamp_tick_us: float | None = None,
    mismatch: str | None = None,
) -> Scenario:
    """Build a named scenario (see :data:`SCENARIOS`).

    Parameters
    ----------
    name : str
        ``spheres-stationary``, ``spheres-linear``, ``spheres-rotate``, ``spheres-chaos``,
        ``needle-stationary``, ``needle-straight``, ``needle-45``, ``dualplane-needle``, ``needle-insertion``,
        ``spheres-mismatch-<key>`` for each key of :data:`MISMATCHES`.
    n_frames : int, optional
        Undersampled frames in all (planes interleaved); default per scenario.
    seed : int
        Seeds marker jitter, motion and noise.
    header : SequenceHeader, optional
        Default: the paper's protocol with the scenario's planes. Must have the planes the scenario needs.
    snr : float, optional
        Fully sampled echo-1 image SNR (see :func:`smarttrack.simulation.stream.noise_sigma`); default the
        scenario's (40; 25 for ``spheres-mismatch-*``); ``float('inf')`` for no noise.
    grid : SimulationGrid, optional
        Device-neighbourhood lattice of the stream.
    background : Background, optional
        Replace the scenario's phantom/coils/field.
    traj : bool
        Lines carry their k positions as ``traj`` (acquisition order), as a scanner with a measured or
        computed trajectory sends them.
    stamp_tick_us : float, optional
        Tick of the lines' ``acquisition_time_stamp`` (default ``header.tick_us``; required for a header
        without a tick).
    mismatch : str, optional
        A key of :data:`MISMATCHES` applied to a spheres scenario (``spheres-stationary``, ``-linear``,
        ``-rotate``, ``-chaos``): its devices and background differ from the template as that mismatch
        says, the positions, motion and noise stay the scenario's (``spheres-linear`` with ``radius-80``:
        the 20 % smaller spheres moving). Default: none.
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}")
    spec = SCENARIOS[name]
    if header is None:
        header = paper_header(f"sim-{name}-{seed}", planes=spec.planes)
    elif len(header.planes) != len(spec.planes):
        raise ValueError(f"scenario {name!r} needs {len(spec.planes)} plane(s), the header has {len(header.planes)}")
    n = spec.n_frames if n_frames is None else int(n_frames)
    if n < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    rng = np.random.default_rng(seed)
    duration = n * header.profiles_per_frame * header.tr_ms * 1e-3
    if mismatch is not None:
        if not spec.spheres:
            raise ValueError(f"mismatch applies to the spheres scenarios, not {name!r}")
        if mismatch not in MISMATCHES:
            raise ValueError(f"unknown mismatch {mismatch!r}; known: {sorted(MISMATCHES)}")
    extra = () if mismatch is None else (MISMATCHES[mismatch],)
    phantom, motion, tracks, device, *offres = spec.build(header, rng, duration, *extra)
    if background is None:
        background = Background(phantom, CoilModel.default(header.n_coils), offres[0] if offres else FieldModel())
    sim = StreamSimulator(
        header,
        background,
        tracks,
        motion,
        n_frames=n,
        snr=spec.snr if snr is None else snr,
        seed=int(rng.integers(2**31)),
        grid=grid or _default_grid(name),
        slice_step_mm=1.0 if "needle" in name else 0.5,
        traj=traj,
        stamp_tick_us=stamp_tick_us,
    )
    truth = GroundTruth(_frame_truth(sim), position_fn=lambda t: sim.positions_at(t))

    def record_plane(g: int, geometry: PlaneGeometry) -> None:
        # The plane each frame was acquired in, as the stream ran (it may follow plane requests).
        f = truth.frames[g]
        truth.frames[g] = FrameTruth(
            f.measurement_uid, f.plane, f.frame, f.time_s, f.position_mm, geometry.to_plane_mm(f.position_mm), geometry
        )

    sim.on_frame = record_plane
    return Scenario(name, header, device, len(tracks), n, sim, truth)


def _frame_truth(sim: StreamSimulator) -> list[FrameTruth]:
    h = sim.header
    times = np.array([sim.frame_time_s(g) for g in range(sim.n_frames)])
    pos = sim.positions_at(times)
    frames = []
    for g in range(sim.n_frames):
        plane, rep = sim.frame_of(g)
        geom = h.planes[plane]
        frames.append(FrameTruth(h.measurement_uid, plane, rep, float(times[g]), pos[g], geom.to_plane_mm(pos[g])))
    return frames


def write_mrd(scenario: Scenario, path: str | os.PathLike, *, truth_path: str | os.PathLike | None = None) -> int:
    """Write the scenario's stream as an ISMRMRD file (truth embedded), and the truth as JSON lines.

    Returns the number of acquisitions written.
    """
    from smarttrack.protocol import mrd

    n = mrd.write_mrd(
        path, scenario.header, (line for _, line in scenario.lines()), truth_json=scenario.truth.to_jsonl()
    )
    if truth_path is not None:
        scenario.truth.save(truth_path)
    return n
