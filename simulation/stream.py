"""A scanner stream: ReadoutLines exactly as the scanner sends them, with devices and an analytic background.

Acquisition order: frames of ``profiles_per_frame`` TRs, planes interleaved frame by frame; each TR holds
one profile with all echoes. A line is stamped at its echo centre (``TR start + TE``), which is also the
time at which motion is evaluated (per readout, not per frame).

Each echo is sampled where the header says it is: forward sample ``s`` of echo ``e`` on profile ``p`` lies at
``k = (s - header.echo_center(e)) / n_samples * (cos, sin)(angles_rad[p])`` and is acquired at
``sample_times_s(header)[e, s]``, so an off-centre reversed echo (``echo_center_samples``) reaches past
|k| = 0.5. A line can carry that k as its ``traj`` (acquisition order); its ``center_sample`` is its echo's
forward-order centre, rounded to a sample, as the wire protocol has it.

Signal of a line: the analytic background (:mod:`smarttrack.simulation.phantom`) plus, for each device,
its *perturbation* of the background: inside a box around the device the signal of the true spins
(metal removed, device field plus background off-resonance) minus the signal of the background spins it
replaces, so the sum is the object with the device in it. The device neighbourhood is simulated on its own
lattice (fixed in plane coordinates, so the device sits at its true sub-voxel position), at its true
through-slice position in the excited slab, with the sphere's closed-form field (templates use the Fourier
field of a voxelized sphere), the local background density and T2*, and the B0 gradient; coil sensitivity
and noise are applied per line. This is not the tracker's template times a phase ramp.

A neighbourhood is simulated once for all profiles ("state") and reused: in-plane motion is an exact phase
ramp of it plus the B0 gradient's frequency change, through-slice motion selects states on a grid of slice
offsets (``slice_step_mm``) and interpolates between the two nearest. The local background pattern is the
one at the state's creation and travels with the device.

Planes that move (a scanner honouring plane requests): :meth:`StreamSimulator.request_plane` queues a new
geometry for a plane, applied from a later frame on, as a scanner applies a new slice position at the start of
a frame, never within one. A frame's lines then carry the moved plane (``position``), its background and
devices are simulated where that plane now is, and :attr:`StreamSimulator.geometries` records the plane each
frame used. Only translations are applied: a rotated request is refused, as the tracker's templates (and a
scanner mid-measurement) keep the orientation.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from smarttrack.forward.devices import DeviceModel
from smarttrack.forward.forecast import forecast_echo, plane_gradient, separable_background_echo
from smarttrack.forward.spins import SimulationGrid, device_spins
from smarttrack.forward.timing import sample_times_s, white_marker_kz_rad_per_mm
from smarttrack.protocol.consistency import DIRECTION_TOLERANCE
from smarttrack.protocol.messages import AcqFlag, EncodingIdx, PlaneGeometry, ReadoutLine, SequenceHeader, flags_of
from smarttrack.protocol.trajectory import radial_trajectory

from .motion import RigidMotion
from .phantom import Background, slab_factor
from .sequence import frame_profiles

__all__ = ["DeviceTrack", "StreamSimulator", "noise_sigma", "background_lines"]

logger = logging.getLogger(__name__)


@dataclass
class DeviceTrack:
    """A device and its origin's scanner position over time: ``position_at((n,) s) -> (n, 3) mm``."""

    model: DeviceModel
    position_at: Callable[[np.ndarray], np.ndarray]


def noise_sigma(header: SequenceHeader, snr: float | None) -> float:
    """Complex noise std per k-space sample for an image SNR ``snr``.

    ``snr`` is the SNR of a fully sampled echo-1 image (all ``n_profiles``) of unit proton density and unit
    coil sensitivity, reconstructed with ideal radial density compensation ``w = |k| pi / (n_p n_s)``, for
    which ``sum w^2 = pi^2 / (12 n_p n_s)``: ``sigma_k = sqrt(12 n_p n_s) / (pi snr)``. An undersampled
    frame has ``sqrt(acceleration)`` times less.
    """
    if snr is None or np.isinf(snr):
        return 0.0
    if not snr > 0:
        raise ValueError(f"snr must be positive (or None for no noise), got {snr}")
    return float(np.sqrt(12 * header.n_profiles * header.n_samples) / (np.pi * snr))


def background_lines(
    bg: Background,
    header: SequenceHeader,
    plane: int,
    rot: np.ndarray,
    trans: np.ndarray,
    k: np.ndarray,
    t_s: np.ndarray,
    kz: np.ndarray,
    geometry: PlaneGeometry | None = None,
) -> np.ndarray:
    """Analytic background of ``n`` lines: ``k`` ``(n, S, 2)``, ``t_s`` ``(n, S)`` after excitation,
    ``kz`` ``(n,)`` rad/mm, pose per line -> ``(n, n_coils, S)`` complex128; in ``geometry`` (default the
    header's plane ``plane``)."""
    geom = header.planes[plane] if geometry is None else geometry
    px = np.asarray(header.pixel_mm)
    read, phase, normal = (np.asarray(v, dtype=np.float64) for v in (geom.read_dir, geom.phase_dir, geom.slice_dir))
    p0 = np.asarray(geom.position_mm, dtype=np.float64)
    g_px, g_z = plane_gradient(geom, px, bg.offres.gradient_hz_per_mm)
    f_p0 = bg.offres.at(p0)
    amps = np.asarray(bg.coils.amplitudes)
    out = np.zeros((k.shape[0], amps.shape[0], k.shape[1]), dtype=np.complex128)
    waves = np.asarray(bg.coils.wavevectors_per_mm, dtype=np.float64)
    g_m = np.stack([waves @ read * px[0], waves @ phase * px[1]], -1)  # (m, 2) cycles/pixel
    moved = k + g_px * t_s[..., None]
    specs = bg.phantom.kspaces(geom, header.pixel_mm, rot, trans, moved, g_m, t_s)
    demod = np.exp(-2j * np.pi * f_p0 * t_s)
    for m, q in enumerate(waves):
        kappa = kz[:, None] + 2 * np.pi * (q @ normal) - 2 * np.pi * g_z * t_s
        term = specs[m] * slab_factor(kappa, header.slice_thickness_mm, bg.slice_scale) * demod
        term *= np.exp(2j * np.pi * (q @ p0))
        out += amps[None, :, m, None] * term[:, None, :]
    return out


@dataclass
class _Ref:
    uv_mm: np.ndarray  # in-plane position at which the states were simulated
    z_mm: float  # first slice offset seen: the slice-offset grid is anchored there
    rot: np.ndarray  # phantom pose at that time (local background)
    trans: np.ndarray
    geometry: PlaneGeometry  # the plane at that time (states depend on its orientation only)


class StreamSimulator:
    """Lines of a simulated measurement (see the module docstring).

    Parameters
    ----------
    header : SequenceHeader
    background : Background
    tracks : list of DeviceTrack
    phantom_motion : RigidMotion
        Pose of the background phantom over time.
    n_frames : int
        Undersampled frames in all (planes interleaved).
    snr : float or None
        See :func:`noise_sigma`.
    seed : int
        Noise seed.
    grid : SimulationGrid
        Device-neighbourhood lattice (its own, not the template's).
    slice_step_mm : float
        Spacing of the through-slice states.
    lattice_phase : (3,) float
        Offset of the neighbourhood lattice in spacings, fixed in plane coordinates.
    eps : float
        finufft tolerance of the neighbourhood transforms.
    traj : bool
        Lines carry their k positions as ``traj`` (float32, acquisition order, cycles/pixel).
    stamp_tick_us : float, optional
        Tick of ``acquisition_time_stamp``; default ``header.tick_us``. Required when the header has no tick
        (``tick_us=None``: a vendor stream whose receiver must infer it).
    """

    def __init__(
        self,
        header: SequenceHeader,
        background: Background,
        tracks: list[DeviceTrack],
        phantom_motion: RigidMotion,
        *,
        n_frames: int,
        snr: float | None,
        seed: int = 0,
        grid: SimulationGrid | None = None,
        slice_step_mm: float = 0.5,
        lattice_phase=(0.37, 0.61, 0.0),
        eps: float = 1e-5,
        traj: bool = False,
        stamp_tick_us: float | None = None,
    ):
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        tick_us = header.tick_us if stamp_tick_us is None else stamp_tick_us
        if tick_us is None or not tick_us > 0:
            raise ValueError(
                f"stamp_tick_us must be positive when the header's tick_us is {header.tick_us}, got {stamp_tick_us}"
            )
        if background.coils.n_coils != header.n_coils:
            raise ValueError(f"coil model has {background.coils.n_coils} coils, the header {header.n_coils}")
        self.header = header
        self.background = background
        self.tracks = list(tracks)
        self.phantom_motion = phantom_motion
        self.n_frames = int(n_frames)
        self.sigma = noise_sigma(header, snr)
        self.seed = seed
        self.grid = grid or SimulationGrid(spacing_mm=0.25)
        self.slice_step_mm = float(slice_step_mm)
        self.lattice_phase = tuple(float(v) for v in lattice_phase)
        self.eps = eps
        self.traj = bool(traj)
        self.stamp_tick_us = float(tick_us)
        # (n_echoes, n_profiles, n_samples, 2) forward-order k: each echo at its own k = 0 sample
        angles = np.asarray(header.angles_rad)
        self._k = np.stack(
            [radial_trajectory(angles, header.n_samples, header.echo_center(e)) for e in range(header.n_echoes)]
        )
        self._times = sample_times_s(header)
        self._kz = white_marker_kz_rad_per_mm(header)
        self._refs: dict[tuple[int, int], _Ref] = {}
        # Planes as the scanner acquires them now, requests waiting for their frame, and the plane of every
        # frame simulated so far (global frame order).
        self._current = list(header.planes)
        self._pending: list[tuple[int, int, PlaneGeometry]] = []  # (first frame, plane, geometry)
        self._next_frame = 0
        self.geometries: list[PlaneGeometry] = []
        self.n_requests_applied = 0
        self.n_requests_refused = 0
        # Called with (global frame, its plane geometry) as each frame starts (the scenario's truth).
        self.on_frame: Callable[[int, PlaneGeometry], None] | None = None
        self._states: dict[tuple[int, int, int], np.ndarray] = {}
        self.state_seconds = 0.0

    # -- timing ------------------------------------------------------------------------------------
    @property
    def n_planes(self) -> int:
        return len(self.header.planes)

    def frame_of(self, g: int) -> tuple[int, int]:
        """(plane, repetition) of global frame ``g``."""
        return g % self.n_planes, g // self.n_planes

    def frame_lines(self, g: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Profiles ``(L,)``, echoes ``(L,)`` and echo-centre times ``(L,)`` s of frame ``g``'s lines."""
        h = self.header
        plane, rep = self.frame_of(g)
        profiles = frame_profiles(h, rep)
        n_e = h.n_echoes
        tr_index = g * h.profiles_per_frame + np.arange(h.profiles_per_frame)
        prof = np.repeat(profiles, n_e)
        echo = np.tile(np.arange(n_e), h.profiles_per_frame)
        t = np.repeat(tr_index * h.tr_ms * 1e-3, n_e) + np.asarray(h.te_ms)[echo] * 1e-3
        return prof, echo, t

    def frame_time_s(self, g: int) -> float:
        """Mid-time of frame ``g``: halfway between its first and last line."""
        _, _, t = self.frame_lines(g)
        return float((t[0] + t[-1]) / 2)

    @property
    def duration_s(self) -> float:
        return self.n_frames * self.header.profiles_per_frame * self.header.tr_ms * 1e-3

    def positions_at(self, t_s) -> np.ndarray:
        """Device origins ``(n_t, n_devices, 3)`` mm at times ``(n_t,)``."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if not self.tracks:
            return np.zeros((t.size, 0, 3))
        return np.stack([tr.position_at(t) for tr in self.tracks], axis=1)

    # -- moving planes -----------------------------------------------------------------------------
    def request_plane(self, plane: int, geometry: PlaneGeometry, latency_frames: int = 0) -> bool:
        """Move ``plane`` to ``geometry`` from the frame after the next ``latency_frames`` frames on.

        The frame being streamed (its data are simulated when it starts) keeps its plane; with latency 0 the
        next frame (of any plane) starts with the new geometry. A later request for the same plane replaces
        an earlier one due at the same frame or after. Returns False (counted in ``n_requests_refused``) for a
        plane index out of range or a geometry whose directions are not the header plane's: only
        translations are honoured within a measurement.
        """
        if latency_frames < 0:
            raise ValueError(f"latency_frames must be >= 0, got {latency_frames}")
        if not 0 <= plane < self.n_planes or not _same_orientation(self.header.planes[plane], geometry):
            self.n_requests_refused += 1
            return False
        due = self._next_frame + int(latency_frames)
        self._pending = [q for q in self._pending if not (q[1] == plane and q[0] >= due)]
        self._pending.append((due, plane, geometry))
        return True

    def geometry_of(self, g: int) -> PlaneGeometry:
        """The plane frame ``g`` is (or will be) acquired in: as simulated, else the plane as it is now."""
        if g < len(self.geometries):
            return self.geometries[g]
        return self._current[self.frame_of(g)[0]]

    def _start_frame(self, g: int) -> PlaneGeometry:
        """Apply the requests due at frame ``g`` and record the plane it uses."""
        due = [q for q in self._pending if q[0] <= g]
        if due:
            self._pending = [q for q in self._pending if q[0] > g]
            for _, plane, geometry in sorted(due, key=lambda q: q[0]):
                self._current[plane] = geometry
                self.n_requests_applied += 1
        geom = self._current[self.frame_of(g)[0]]
        if g == len(self.geometries):
            self.geometries.append(geom)
        self._next_frame = g + 1
        return geom

    # -- device neighbourhoods ---------------------------------------------------------------------
    def _state(self, i: int, plane: int, n: int) -> np.ndarray:
        key = (i, plane, n)
        if key in self._states:
            return self._states[key]
        import time

        t0 = time.perf_counter()
        h, ref, dev = self.header, self._refs[(i, plane)], self.tracks[i].model
        geom = ref.geometry
        px = np.asarray(h.pixel_mm)
        sp = self.grid.spacing_mm
        centre_mm = sp * np.round(ref.uv_mm / sp)
        z_off = ref.z_mm + n * self.slice_step_mm
        slab = h.slice_thickness_mm * self.background.slice_scale
        spins = device_spins(
            dev,
            h,
            plane,
            self.grid,
            centre_px=tuple(centre_mm / px),
            device_offset_mm=(*(ref.uv_mm - centre_mm), z_off),
            grid_phase=self.lattice_phase,
            slice_mm=slab,
            analytic_field=True,
        )
        n_u, n_v, n_w = spins.shape
        uu, vv = np.meshgrid(spins.u_px, spins.v_px, indexing="ij")
        rho, t2 = self.background.phantom.density_at(
            geom,
            h.pixel_mm,
            ref.rot,
            ref.trans,
            np.concatenate([(ref.uv_mm / px)[None], np.stack([uu.ravel(), vv.ravel()], -1)]),
        )
        rho_uv = rho[1:].reshape(n_u, n_v)
        g_px, g_z = plane_gradient(geom, px, self.background.offres.gradient_hz_per_mm)
        f_p0 = float(self.background.offres.at(np.asarray(geom.position_mm, dtype=np.float64)))
        pos = spins.positions_px()
        zz = np.broadcast_to(spins.z_mm, spins.shape)
        w = spins.weight * rho_uv[:, :, None] * (1.0 - spins.fraction)
        keep = (w != 0).ravel()
        f_bg = f_p0 + pos[..., 0] * g_px[0] + pos[..., 1] * g_px[1] + zz * g_z
        f_all = (spins.offres_hz + f_bg).ravel()[keep]
        pos_k, z_k, w_k = pos.reshape(-1, 2)[keep], zz.ravel()[keep], w.ravel()[keep]
        step = (spins.u_px[1] - spins.u_px[0], spins.v_px[1] - spins.v_px[0])
        out = np.empty((h.n_echoes, h.n_profiles, h.n_samples), dtype=np.complex64)
        for e in range(h.n_echoes):
            k_e = self._k[e]
            t = np.broadcast_to(self._times[e], k_e.shape[:-1])
            with_dev = forecast_echo(w_k, pos_k, z_k, f_all, k_e, t, self._kz[e], eps=self.eps)
            displaced = separable_background_echo(
                spins.weight * rho_uv,
                step,
                (spins.u_px[0], spins.v_px[0]),
                np.ones(n_w),
                spins.z_mm,
                k_e,
                t,
                self._kz[e],
                f0_hz=f_p0,
                gradient_hz_per_px=tuple(g_px),
                gradient_hz_per_mm_slice=g_z,
                eps=self.eps,
            )
            out[e] = (with_dev - displaced) * np.exp(-t / (t2 * 1e-3))
        self._states[key] = out
        dt = time.perf_counter() - t0
        self.state_seconds += dt
        logger.debug("device %d plane %d slice state %d (%.2f mm) in %.2f s", i, plane, n, z_off, dt)
        return out

    def _device_lines(
        self, i: int, plane: int, prof, echo, t_line, pos_mm, geom: PlaneGeometry | None = None
    ) -> np.ndarray:
        """Device ``i``'s contribution ``(L, S)`` (unit coil) to the lines of one frame acquired in ``geom``
        (default the header's plane)."""
        h = self.header
        geom = h.planes[plane] if geom is None else geom
        uv = geom.to_plane_mm(pos_mm)
        z = geom.slice_offset_mm(pos_mm)
        if (i, plane) not in self._refs:
            rot, trans = self.phantom_motion.pose_at(t_line[:1])
            self._refs[(i, plane)] = _Ref(uv[0].copy(), float(z[0]), rot, trans, geom)
        ref = self._refs[(i, plane)]
        q = (z - ref.z_mm) / self.slice_step_mm
        n0 = np.floor(q + 1e-9).astype(int)
        alpha = q - n0
        out = np.zeros((prof.size, h.n_samples), dtype=np.complex128)
        for n in np.unique(n0):
            sel = n0 == n
            a = alpha[sel][:, None]
            lines = self._state(i, plane, int(n))[echo[sel], prof[sel]]
            if np.any(a > 1e-9):
                lines = (1 - a) * lines + a * self._state(i, plane, int(n) + 1)[echo[sel], prof[sel]]
            out[sel] = lines
        px = np.asarray(h.pixel_mm)
        delta_px = (uv - ref.uv_mm) / px
        k = self._k[echo, prof]  # (L, S, 2)
        g_px, _ = plane_gradient(geom, px, self.background.offres.gradient_hz_per_mm)
        t_rel = self._times[echo]  # (L, S) after excitation
        if not np.any(delta_px):
            return out  # still at the state's position
        phase = np.einsum("lsj,lj->ls", k, delta_px) + (delta_px @ g_px)[:, None] * t_rel
        return out * np.exp(-2j * np.pi * phase)

    # -- frames and lines --------------------------------------------------------------------------
    def device_kspace(self, g: int, i: int) -> np.ndarray:
        """Device ``i``'s own noise-free contribution to frame ``g``: ``(L, n_coils, S)`` complex128, forward order,
        the lines of :meth:`frame_lines` (what :meth:`frame_kspace` adds for it; the truth a bound is fitted to)."""
        plane, _ = self.frame_of(g)
        prof, echo, t_line = self.frame_lines(g)
        pos = self.positions_at(t_line)[:, i]
        coil = self.background.coils.at(pos)  # (L, C)
        geom = self.geometry_of(g)
        return coil[:, :, None] * self._device_lines(i, plane, prof, echo, t_line, pos, geom)[:, None, :]

    def frame_kspace(self, g: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, ...]:
        """Forward-order data of frame ``g``: ``(profiles, echoes, times, data (L, n_coils, S) complex64)``."""
        h = self.header
        plane, _ = self.frame_of(g)
        geom = self.geometry_of(g)
        prof, echo, t_line = self.frame_lines(g)
        rot, trans = self.phantom_motion.pose_at(t_line)
        k = self._k[echo, prof]
        t_rel = self._times[echo]
        data = background_lines(self.background, h, plane, rot, trans, k, t_rel, self._kz[echo], geom)
        pos = self.positions_at(t_line)  # (L, n_dev, 3)
        for i in range(len(self.tracks)):
            coil = self.background.coils.at(pos[:, i])  # (L, C)
            lines = self._device_lines(i, plane, prof, echo, t_line, pos[:, i], geom)
            data += coil[:, :, None] * lines[:, None, :]
        if self.sigma > 0 and rng is not None:
            noise = rng.standard_normal((*data.shape, 2), dtype=np.float32) * np.float32(self.sigma / np.sqrt(2))
            data += noise[..., 0] + 1j * noise[..., 1]
        return prof, echo, t_line, data.astype(np.complex64)

    def lines(self) -> Iterator[tuple[float, ReadoutLine]]:
        """``(acquisition_time_s, line)`` in acquisition order, as the scanner sends them (sent_ns = 0)."""
        h = self.header
        rng = np.random.default_rng(self.seed)
        counter = 0
        reverse_bit = AcqFlag.IS_REVERSE.bit
        # The wire's centre is forward order, per echo (MRD files count it in acquisition order instead).
        centres = [int(round(h.echo_center(e))) for e in range(h.n_echoes)]
        self._next_frame, self.geometries = 0, []
        for g in range(self.n_frames):
            plane, rep = self.frame_of(g)
            geom = self._start_frame(g)
            prof, echo, t_line, data = self.frame_kspace(g, rng)
            if self.on_frame is not None:
                self.on_frame(g, geom)
            n = prof.size
            for j in range(n):
                flags = 0
                if j == 0:
                    flags |= flags_of(AcqFlag.FIRST_IN_REPETITION)
                if j == n - 1:
                    flags |= flags_of(AcqFlag.LAST_IN_REPETITION)
                    if g == self.n_frames - 1:
                        flags |= flags_of(AcqFlag.LAST_IN_MEASUREMENT)
                samples = data[j]
                traj = self._k[echo[j], prof[j]].astype(np.float32) if self.traj else None
                if h.is_echo_reversed(int(echo[j])):
                    flags |= reverse_bit
                    samples = samples[:, ::-1]
                    traj = None if traj is None else traj[::-1]
                line = ReadoutLine(
                    measurement_uid=h.measurement_uid,
                    scan_counter=counter,
                    acquisition_time_stamp=int(round(t_line[j] * 1e6 / self.stamp_tick_us)),
                    sent_ns=0,
                    flags=flags,
                    idx=EncodingIdx(
                        kspace_encode_step_1=int(prof[j]), contrast=int(echo[j]), repetition=rep, slice=plane
                    ),
                    data=np.ascontiguousarray(samples),
                    center_sample=centres[echo[j]],
                    position=tuple(float(v) for v in geom.position_mm),
                    read_dir=geom.read_dir,
                    phase_dir=geom.phase_dir,
                    slice_dir=geom.slice_dir,
                    sample_time_us=h.sample_time_us,
                    traj=None if traj is None else np.ascontiguousarray(traj),
                )
                counter += 1
                yield float(t_line[j]), line


def _same_orientation(a: PlaneGeometry, b: PlaneGeometry) -> bool:
    """Whether ``b`` has ``a``'s read, phase and slice directions (within the protocol's tolerance)."""
    return all(
        float(np.max(np.abs(np.subtract(getattr(a, n), getattr(b, n))))) <= DIRECTION_TOLERANCE
        for n in ("read_dir", "phase_dir", "slice_dir")
    )
