"""Rendering for people: one state as a PNG, a rollout as a GIF (matplotlib Agg, never a window).

A frame shows the arena bounds, static segments (walls, box edges) and discs, pedestrians (discs
with an arrow along their velocity), the robot (disc and heading line), a subset of its lidar rays
(hits and max-range misses in different colours), the goal (star and goal-radius circle) and an
optional trail of past positions. Masked (padding) objects are never drawn.

Figures are plain `matplotlib.figure.Figure`s on an Agg canvas: no pyplot, no global backend change,
no window, nothing to close. Every function takes a single-copy state: a brax `State` (its `pipeline_state` is used) or an
`EnvState`. Arrays are converted to numpy once per frame, so jax arrays never reach matplotlib.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from PIL import Image

from otd3_jax.env.types import EnvParams, EnvState

FIGSIZE = (7.5, 6.0)  # inches; at DPI this is the PNG size in pixels (750 x 600).
DPI = 100
MAX_RAYS = 90  # At most this many lidar rays are drawn (every k-th beam).

_C = dict(wall="#222222", disc="#8c8c8c", ped="#f28e2b", robot="#4e79a7", crash="#e15759",
          hit="#e15759", miss="#9ecae9", goal="#59a14f", trail="#4e79a7")


class Frame(NamedTuple):
    """The numpy view of one `EnvState` that a frame needs."""

    pose: np.ndarray  # (3,) x, y, heading.
    goal: np.ndarray  # (2,)
    lidar: np.ndarray  # (num_beams,)
    segments: np.ndarray  # (S, 4) x0, y0, x1, y1 of the valid segments only.
    circles: np.ndarray  # (C, 3) x, y, r of the valid discs only.
    bounds: np.ndarray  # (4,) xmin, ymin, xmax, ymax.
    ped_pos: np.ndarray  # (P, 2) valid pedestrians only.
    ped_vel: np.ndarray  # (P, 2)
    collided: bool  # EnvState.collided (False again once the env has respawned).
    t: int  # Actions taken in this episode.
    event: str  # What the step that led here ended with ("" if nothing; needs a brax State's metrics).


def _figure(dpi: int) -> Figure:
    """A FIGSIZE figure on its own Agg canvas."""
    fig = Figure(figsize=FIGSIZE, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _env_state(state: Any) -> EnvState:
    """The EnvState of a brax `State` or an `EnvState` itself."""
    return getattr(state, "pipeline_state", state)


# brax State metrics -> what the step ended with (the EnvState alone no longer shows it after a reset).
_EVENTS = (("static_collisions", "collision (static), respawned"),
           ("ped_collisions", "collision (pedestrian), respawned"),
           ("goals", "goal reached, new goal"), ("timeouts", "time-out, new goal"))


def _fields(state: Any) -> dict[str, np.ndarray]:
    """The drawn fields of a brax State / EnvState as numpy arrays (any leading axes kept)."""
    g = lambda x: np.asarray(jax.device_get(x))  # noqa: E731
    es = _env_state(state)
    metrics = getattr(state, "metrics", None) or {}
    ev = {k: g(metrics[k]) for k, _ in _EVENTS if k in metrics}
    return dict(events=ev, pose=g(es.pose), goal=g(es.goal), lidar=g(es.lidar), segments=g(es.scene.segments),
                segment_mask=g(es.scene.segment_mask), circles=g(es.scene.circles),
                circle_mask=g(es.scene.circle_mask), bounds=g(es.scene.bounds), ped_pos=g(es.peds.pos),
                ped_vel=g(es.peds.vel), ped_mask=g(es.peds.mask), collided=g(es.collided), t=g(es.t))


def _frame(f: dict[str, np.ndarray]) -> Frame:
    """A Frame from single-copy numpy fields, masked rows dropped."""
    if f["pose"].shape != (3,):
        raise ValueError(f"expected a single-copy state (pose of shape (3,)), got pose {f['pose'].shape}; "
                         "index a batched or stacked state first, e.g. jax.tree.map(lambda x: x[0], state)")
    sm, cm, pm = f["segment_mask"].astype(bool), f["circle_mask"].astype(bool), f["ped_mask"].astype(bool)
    event = next((text for k, text in _EVENTS if k in f["events"] and f["events"][k] > 0), "")
    return Frame(pose=f["pose"], goal=f["goal"], lidar=f["lidar"], segments=f["segments"][sm],
                 circles=f["circles"][cm], bounds=f["bounds"], ped_pos=f["ped_pos"][pm],
                 ped_vel=f["ped_vel"][pm], collided=bool(f["collided"]), t=int(f["t"]), event=event)


def to_frame(state: Any) -> Frame:
    """Numpy Frame of a single-copy brax `State` or `EnvState` (a Frame is returned as is)."""
    if isinstance(state, Frame):
        return state
    return _frame(_fields(state))


def render_frame(
    state: Any,
    params: EnvParams,
    ax: Axes | None = None,
    trail: np.ndarray | None = None,
    show_lidar: bool = True,
    title: str | None = None,
) -> tuple[Figure, Axes]:
    """Draw one single-copy state.

    Args:
      state: brax `State`, `EnvState` or a `Frame` of one env copy.
      params: the env's static parameters (robot, pedestrian and goal radii, lidar range).
      ax: axes to draw on (a new FIGSIZE figure when None); it is not cleared.
      trail: optional (T, 2) past robot positions, drawn as a line (NaN rows break it).
      show_lidar: draw every k-th lidar ray (at most MAX_RAYS), hits and misses in two colours.
      title: axes title; default "t=<actions in episode>  pos=(x, y)", plus what the last step ended
        with (collision and respawn, goal, time-out) when `state` is a brax State.
    Returns:
      (figure, axes).
    """
    fr = to_frame(state)
    if ax is None:
        fig = _figure(DPI)
        ax = fig.add_axes((0.07, 0.08, 0.66, 0.84))
    fig = ax.figure
    x, y, th = (float(v) for v in fr.pose)
    xmin, ymin, xmax, ymax = (float(v) for v in fr.bounds)

    # ARENA AND STATIC GEOMETRY.
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, ls="--", lw=0.8,
                           ec="#bbbbbb", zorder=0))
    if len(fr.segments):
        ax.add_collection(LineCollection(fr.segments.reshape(-1, 2, 2), colors=_C["wall"], lw=2.5, zorder=3,
                                         capstyle="round"))
    if len(fr.circles):
        ax.add_collection(PatchCollection([Circle(c[:2], c[2]) for c in fr.circles], fc=_C["disc"],
                                          ec=_C["wall"], lw=1.0, zorder=3))

    # LIDAR: beam i at heading + 2*pi*i/N (D8).
    n = len(fr.lidar)
    if show_lidar and n:
        idx = np.arange(0, n, int(np.ceil(n / MAX_RAYS)))
        r = fr.lidar[idx]
        a = th + 2.0 * np.pi * idx / n
        ends = np.stack([x + r * np.cos(a), y + r * np.sin(a)], -1)
        starts = np.broadcast_to(np.array([x, y]), ends.shape)
        hit = r < params.max_range - 1e-4
        for m, c, lw in ((~hit, _C["miss"], 0.5), (hit, _C["hit"], 0.6)):
            if m.any():
                ax.add_collection(LineCollection(np.stack([starts[m], ends[m]], 1), colors=c, lw=lw,
                                                 alpha=0.7, zorder=1))
        ax.scatter(ends[hit, 0], ends[hit, 1], s=5, c=_C["hit"], zorder=4, linewidths=0)

    # PEDESTRIANS: disc and an arrow showing 1 s of motion from the centre.
    if len(fr.ped_pos):
        ax.add_collection(PatchCollection([Circle(p, params.ped_radius) for p in fr.ped_pos], fc=_C["ped"],
                                          ec="#9c5a16", lw=1.0, alpha=0.9, zorder=5))
        moving = np.linalg.norm(fr.ped_vel, axis=-1) > 1e-3
        if moving.any():
            p, v = fr.ped_pos[moving], fr.ped_vel[moving]
            ax.quiver(p[:, 0], p[:, 1], v[:, 0], v[:, 1], angles="xy", scale_units="xy", scale=1.0,
                      width=0.005, color="#6b3c0c", zorder=6)

    # TRAIL, GOAL, ROBOT.
    if trail is not None and len(trail):
        tr = np.asarray(trail, float).reshape(-1, 2)
        ax.plot(tr[:, 0], tr[:, 1], ls=":", lw=1.5, color=_C["trail"], zorder=2)
    gx, gy = (float(v) for v in fr.goal)
    ax.add_patch(Circle((gx, gy), params.goal_radius, fill=False, ls="--", ec=_C["goal"], lw=1.2, zorder=6))
    ax.plot([gx], [gy], marker="*", ms=14, color=_C["goal"], mec="#2d5e28", zorder=7, ls="none")
    rc = _C["crash"] if fr.collided else _C["robot"]
    ax.add_patch(Circle((x, y), params.robot_radius, fc=rc, ec="#1f3d5c", lw=1.2, zorder=8))
    hl = 1.6 * params.robot_radius
    ax.plot([x, x + hl * np.cos(th)], [y, y + hl * np.sin(th)], color="#10202f", lw=2.0, zorder=9,
            solid_capstyle="round")

    # AXES AND LEGEND.
    pad = 0.3
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title is None:
        title = f"t={fr.t}  pos=({x:.2f}, {y:.2f})" + ("  COLLISION" if fr.collided else "")
        title += f"  [{fr.event}]" if fr.event else ""
    ax.set_title(title, fontsize=10)
    handles = [Line2D([], [], color=_C["wall"], lw=2.5, label="wall / box")]  # Only what is drawn.
    if len(fr.circles):
        handles.append(Line2D([], [], marker="o", ls="none", ms=9, mfc=_C["disc"], mec=_C["wall"], label="static disc"))
    if len(fr.ped_pos):
        handles.append(Line2D([], [], marker="o", ls="none", ms=9, mfc=_C["ped"], mec="#9c5a16", label="pedestrian"))
    handles += [Line2D([], [], marker="o", ls="none", ms=9, mfc=_C["robot"], mec="#1f3d5c", label="robot"),
                Line2D([], [], marker="*", ls="none", ms=12, color=_C["goal"], label="goal")]
    if show_lidar:
        handles += [Line2D([], [], color=_C["hit"], lw=1, label="lidar hit"),
                    Line2D([], [], color=_C["miss"], lw=1, label="lidar max range")]
    if trail is not None:
        handles.append(Line2D([], [], color=_C["trail"], ls=":", lw=1.5, label="trail"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    return fig, ax


def save_png(state: Any, params: EnvParams, path: str, **kw: Any) -> None:
    """Render one single-copy state (see `render_frame` for `kw`) to a FIGSIZE x DPI PNG at `path`."""
    fig, _ = render_frame(state, params, **kw)
    fig.savefig(path, dpi=DPI)


def _frames(states: Any) -> list[Frame]:
    """Frames of a sequence of single-copy states or of one pytree with a leading time axis."""
    if isinstance(states, Sequence):
        return [to_frame(s) for s in states]
    f = _fields(states)  # One device->host transfer for the whole rollout.
    if f["pose"].ndim != 2:
        raise ValueError(f"expected a stacked state with pose of shape (T, 3), got {f['pose'].shape}")
    return [_frame(jax.tree.map(lambda x: x[t], f)) for t in range(f["pose"].shape[0])]


def _trail_upto(pos: np.ndarray, t: int, jump: float) -> np.ndarray:
    """Positions (n, 2) from the last jump (a respawn) up to and including pos[t]."""
    p = pos[: t + 1]
    gaps = np.nonzero(np.linalg.norm(np.diff(p, axis=0), axis=-1) > jump)[0]
    return p[gaps[-1] + 1:] if len(gaps) else p


def save_gif(states: Any, params: EnvParams, path: str, fps: int = 8, trail: bool = True,
             show_lidar: bool = True, dpi: int = 80, colors: int = 64) -> None:
    """Render a rollout of one env copy as an animated, looping GIF (pillow).

    Args:
      states: a sequence of single-copy brax `State`s / `EnvState`s, or one such pytree stacked
        along a leading time axis (e.g. the output of `lax.scan`), T frames.
      params: the env's static parameters.
      path: output `.gif` path.
      fps: frames per second.
      trail: draw the robot positions so far; a jump larger than 4 * v_max * dt (a respawn after a
        collision, often into a new scene) restarts it.
      show_lidar: draw lidar rays.
      dpi: resolution; frames are FIGSIZE * dpi pixels (600 x 480 at the default 80).
      colors: size of the one palette shared by all frames (no dithering: smaller files).
    """
    frames = _frames(states)
    if not frames:
        raise ValueError("save_gif: no states to render")
    pos = np.stack([f.pose[:2] for f in frames])
    jump = 4.0 * params.v_max * params.dt
    fig = _figure(dpi)
    ax = fig.add_axes((0.07, 0.08, 0.66, 0.84))
    rgb = []
    for t, fr in enumerate(frames):
        ax.clear()
        render_frame(fr, params, ax=ax, trail=_trail_upto(pos, t, jump) if trail else None, show_lidar=show_lidar)
        fig.canvas.draw()
        rgb.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    # One palette from a few frames (first, middle, last): consistent colours across frames.
    sample = Image.fromarray(np.concatenate([rgb[0], rgb[len(rgb) // 2], rgb[-1]], axis=0))
    pal = sample.quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    entries = np.array(pal.getpalette(), np.int32).reshape(-1, 3)
    entries[np.argmin(np.abs(entries - 255).sum(-1))] = 255  # Median cut averages white to off-white.
    images = []
    for a in rgb:  # Exact nearest-entry mapping (PIL's palette cache is coarse and tints near-white).
        packed = (a[..., 0].astype(np.int32) << 16) | (a[..., 1].astype(np.int32) << 8) | a[..., 2]
        uniq, inv = np.unique(packed.ravel(), return_inverse=True)
        u = np.stack([uniq >> 16, (uniq >> 8) & 255, uniq & 255], -1)
        idx = np.argmin(((u[:, None, :] - entries[None]) ** 2).sum(-1), axis=1).astype(np.uint8)
        im = Image.frombytes("P", (a.shape[1], a.shape[0]), idx[inv].tobytes())
        im.putpalette(entries.astype(np.uint8).ravel().tolist())
        images.append(im)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)


def frame_to_array(state: Any, params: EnvParams, **kw: Any) -> np.ndarray:
    """Render one state to an (H, W, 3) uint8 RGB array (e.g. for TensorBoard)."""
    fig, _ = render_frame(state, params, **kw)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))


__all__ = ["Frame", "to_frame", "render_frame", "save_png", "save_gif", "frame_to_array"]
