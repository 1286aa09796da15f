"""Videos like the paper's: the sliding-window anatomical image with the tracked devices drawn on top.

An MP4 when ffmpeg is on the PATH (matplotlib's FFMpegWriter), otherwise an animated GIF (matplotlib's
PillowWriter); :func:`render_tracking_video` returns the path it wrote so callers can say which.
Coordinates: an image is ``(ny, nx) = (phase, read)`` with pixel ``(i, j)`` at
``(u, v) = ((j - nx // 2) * dx, (i - ny // 2) * dy)`` mm from the FOV centre; devices are drawn at their
``plane_mm`` (u, v), so the overlay needs no conversion beyond the image extent.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from smarttrack.protocol.messages import DeviceState, Image, PoseFrame

from .plotting import pyplot

log = logging.getLogger(__name__)

STATE_MARKERS = {
    DeviceState.TRACKING: "o",
    DeviceState.REACQUIRED: "o",
    DeviceState.COASTING: "x",
    DeviceState.LOST: "x",
}


def image_extent_mm(image: Image) -> tuple[float, float, float, float]:
    """``(left, right, bottom, top)`` for ``imshow(origin="upper")``: pixel edges in (u, v) mm."""
    ny, nx = image.data.shape
    dx, dy = image.pixel_spacing_mm
    left, right = (-(nx // 2) - 0.5) * dx, (nx - nx // 2 - 0.5) * dx
    top, bottom = (-(ny // 2) - 0.5) * dy, (ny - ny // 2 - 0.5) * dy
    return left, right, bottom, top


def video_writer(fps: float):
    """``(writer, suffix)``: FFMpegWriter/.mp4 when ffmpeg is available, else PillowWriter/.gif."""
    from matplotlib import animation

    if animation.writers.is_available("ffmpeg"):
        return animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"]), ".mp4"
    return animation.PillowWriter(fps=fps), ".gif"


def render_tracking_video(
    images: Sequence[Image],
    poses: Sequence[PoseFrame],
    out_stem: str | Path,
    fps: float = 10.0,
    trail: int = 15,
    max_frames: int | None = None,
) -> Path:
    """Render one panel per plane: each anatomical image with the devices of its (plane, frame).

    Parameters
    ----------
    images : sequence of Image
        Anatomical images in arrival order (other kinds are ignored).
    poses : sequence of PoseFrame
        Poses of the same measurement; matched to images by ``(plane, frame)``.
    out_stem : path
        Output path without suffix; ``.mp4`` or ``.gif`` is appended.
    trail : int
        Earlier positions of each device drawn as a fading line.
    max_frames : int, optional
        Keep only the last ``max_frames`` images (GIFs of long recordings get large).

    Returns
    -------
    Path of the written video.
    """
    plt = pyplot()

    anat = [im for im in images if im.kind == "anatomical"]
    if not anat:
        raise ValueError("no anatomical images to render")
    if max_frames is not None:
        anat = anat[-max_frames:]
    by_key = {(p.plane, p.frame): p for p in poses}
    planes = sorted({im.plane for im in anat})
    writer, suffix = video_writer(fps)
    out = Path(str(out_stem) + suffix)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(planes), figsize=(4.2 * len(planes), 4.4), squeeze=False)
    panels = {}
    for ax, plane in zip(axes[0], planes, strict=True):
        first = next(im for im in anat if im.plane == plane)
        vmax = float(np.percentile(first.data, 99.5)) or 1.0
        art = ax.imshow(first.data, cmap="gray", origin="upper", extent=image_extent_mm(first), vmin=0, vmax=vmax)
        ax.set_xlabel("u along read (mm)")
        ax.set_ylabel("v along phase (mm)")
        title = ax.set_title(f"plane {plane}")
        panels[plane] = {"im": art, "ax": ax, "title": title, "dots": [], "history": {}}
    colors = plt.get_cmap("tab10")
    with writer.saving(fig, str(out), dpi=72):
        for im in anat:
            panel = panels[im.plane]
            panel["im"].set_data(im.data)
            for artist in panel["dots"]:
                artist.remove()
            panel["dots"] = []
            pose = by_key.get((im.plane, im.frame))
            devices = pose.devices if pose is not None else ()
            for d in devices:
                hist = panel["history"].setdefault(d.id, [])
                hist.append(d.plane_mm)
                del hist[:-trail]
                c = colors(d.id % 10)
                h = np.asarray(hist)
                (line,) = panel["ax"].plot(h[:, 0], h[:, 1], "-", color=c, alpha=0.5, lw=1)
                (dot,) = panel["ax"].plot(
                    [d.plane_mm[0]], [d.plane_mm[1]], STATE_MARKERS.get(d.state, "o"), mfc="none", mec=c, ms=9, mew=1.5
                )
                panel["dots"] += [line, dot]
            t = pose.acquisition_time_s if pose is not None else float("nan")
            panel["title"].set_text(f"plane {im.plane}  frame {im.frame}  t = {t:.1f} s  devices {len(devices)}")
            writer.grab_frame()
    plt.close(fig)
    log.info("wrote %s (%d frames)", out, len(anat))
    return out
