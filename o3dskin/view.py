"""Viewing and rendering with Open3D, on plain arrays.

* :func:`render_frames` renders an animation (F, n, 3) of a mesh or a point cloud (optionally with skeleton
  lines) to RGB images with Open3D's legacy ``Visualizer`` in a hidden window.  Headless, Open3D 0.20 falls back
  to an EGL off-screen context (Mesa llvmpipe) when there is no X display; if that fails too, a private Xvfb is
  started (:func:`virtual_display`), and as a last resort the Filament ``OffscreenRenderer`` is used (about 10x
  slower on a CPU, and seen to hang in ``render_to_image`` on Mesa lavapipe).  Measured here (2 cores, Mesa
  llvmpipe, EGL): 120 frames at 640x480 of a 12.5k-vertex human mesh in ~1.2 s (~10 ms/frame); a 51k-vertex
  sphere filling the view ~52 ms/frame; point clouds ~8 ms/frame.
  Shading is a fixed Lambert light baked into the vertex colours (identical on every backend).
* :func:`save_animation` writes ``.gif`` (Pillow), ``.png`` (first frame) or ``.mp4`` (imageio-ffmpeg, the
  ``mp4`` extra), atomically.
* :func:`weight_colors` / :func:`segment_colors` turn skinning weights into vertex colours.
* :func:`view` opens an interactive player window (space, arrows, [ ], K, B, C, G, Q).

Open3D is imported lazily, so the colour helpers and :func:`save_animation` work without it.
"""
from __future__ import annotations

import contextlib
import os
import select
import shutil
import subprocess
import sys
import time
from typing import Iterator, Mapping, Sequence

import numpy as np

__all__ = [
    "RenderError",
    "virtual_display",
    "auto_camera",
    "render_frames",
    "save_animation",
    "weight_colors",
    "segment_colors",
    "view",
    "VIEW_KEYS_HELP",
]

MESH_COLOR = (0.72, 0.72, 0.78)
POINT_COLOR = (0.15, 0.35, 0.75)
SKELETON_COLOR = (0.9, 0.1, 0.1)


class RenderError(RuntimeError):
    """Rendering could not be done (no GL context, no display, missing optional package)."""


# ----------------------------------------------------------------------------------------------
# input checking
# ----------------------------------------------------------------------------------------------
def _check_frames(frames, name: str = "frames") -> np.ndarray:
    a = np.asarray(frames, dtype=np.float64)
    if a.ndim == 2 and a.shape[-1] == 3:
        a = a[None]
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (F, n, 3) (or (n, 3) for one frame), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name}: empty (shape {a.shape})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


def _check_faces(faces, n: int) -> np.ndarray | None:
    if faces is None:
        return None
    f = np.asarray(faces)
    if f.size == 0:
        return None
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (m, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise ValueError("faces: must hold integer vertex indices")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n:
        raise ValueError(f"faces: indices must be in [0, {n - 1}], got [{f.min()}, {f.max()}]")
    return f


def _check_colors(colors, F: int, n: int, name: str = "colors") -> np.ndarray | None:
    """-> None, (n, 3) or (F, n, 3) float64 in [0, 1]."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.shape not in ((n, 3), (F, n, 3)):
        raise ValueError(f"{name}: expected shape ({n}, 3) or ({F}, {n}, 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.integer):
        c = c.astype(np.float64) / 255.0
    c = np.asarray(c, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return np.clip(c, 0.0, 1.0)


def _check_skeleton(skeleton_frames, parents, F: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    if skeleton_frames is None:
        return None, None
    s = _check_frames(skeleton_frames, "skeleton_frames")
    if s.shape[0] != F:
        raise ValueError(f"skeleton_frames: has {s.shape[0]} frames, the animation has {F}")
    B = s.shape[1]
    if parents is None:
        raise ValueError("parents: needed with skeleton_frames (one parent index per joint, -1 for the root)")
    p = np.asarray(parents)
    if p.shape != (B,) or not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"parents: expected {B} integer indices, got shape {p.shape} dtype {p.dtype}")
    if np.any((p < -1) | (p >= B)):
        raise ValueError(f"parents: indices must be in [-1, {B - 1}]")
    child = np.nonzero(p >= 0)[0]
    lines = np.stack([child, p[child]], axis=1).astype(np.int32)
    return s, lines


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size: expected (width, height), got {size!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ValueError(f"size: width and height must be in [16, 8192], got {w}x{h}")
    return w, h


def _check_rgb(c, name: str) -> tuple[float, float, float]:
    a = np.asarray(c, dtype=np.float64).ravel()
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected an RGB triple in [0, 1], got {c!r}")
    return tuple(float(v) for v in np.clip(a, 0.0, 1.0))


# ----------------------------------------------------------------------------------------------
# display / GL context
# ----------------------------------------------------------------------------------------------
@contextlib.contextmanager
def virtual_display(width: int = 1280, height: int = 1024, depth: int = 24,
                    timeout: float = 10.0) -> Iterator[str]:
    """Run a private Xvfb on a free display number, set ``DISPLAY`` for this process, stop it on exit.

    Yields the display name (``":N"``).  The free number is chosen by Xvfb itself (``-displayfd``),
    so concurrent users cannot collide.
    """
    exe = shutil.which("Xvfb")
    if exe is None:
        raise RenderError("Xvfb not found: install it (Debian: apt-get install xvfb) or run with a display")
    r, w = os.pipe()
    try:
        proc = subprocess.Popen(
            [exe, "-displayfd", str(w), "-screen", "0", f"{width}x{height}x{depth}", "-nolisten", "tcp"],
            pass_fds=(w,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    finally:
        os.close(w)
    try:
        buf = b""
        deadline = time.monotonic() + timeout
        while not buf.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                raise RenderError(f"Xvfb did not start (exit code {proc.poll()})")
            ready, _, _ = select.select([r], [], [], min(left, 0.5))
            if ready:
                chunk = os.read(r, 64)
                if not chunk and proc.poll() is not None:
                    raise RenderError(f"Xvfb did not start (exit code {proc.poll()})")
                buf += chunk
        display = ":" + buf.decode().strip()
    except BaseException:
        proc.terminate()
        proc.wait(5)
        os.close(r)
        raise
    os.close(r)
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = display
    try:
        yield display
    finally:
        if old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = old
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _o3d():
    try:
        from ._lazy import open3d
        o3d = open3d()
    except ImportError as e:  # pragma: no cover - the package needs open3d
        raise RenderError("open3d is not installed: pip install o3dskin[cpu] (or o3dskin[cuda])") from e
    return o3d


@contextlib.contextmanager
def _quiet_fd2() -> Iterator[None]:
    """Send the process's file descriptor 2 to /dev/null for the duration (C libraries' stderr)."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2: nothing to hide
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _create_window(vis, stack: contextlib.ExitStack, *, title: str, width: int, height: int,
                   visible: bool) -> None:
    """Open the legacy visualizer's window; with no display and no EGL, retry under a private Xvfb."""
    o3d = _o3d()

    def attempt() -> bool:
        # GLFW/Mesa print platform-probing noise ("XDG_RUNTIME_DIR is invalid", "no supported platform")
        # straight to fd 2 while looking for a display; failure is reported by our own error below
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), _quiet_fd2():
            return bool(vis.create_window(window_name=title, width=width, height=height, visible=visible))

    if attempt():
        return
    if not os.environ.get("DISPLAY") and shutil.which("Xvfb"):
        stack.enter_context(virtual_display())
        if attempt():
            return
    raise RenderError("could not create an OpenGL context for Open3D's visualizer (no X display, no EGL; "
                      "install xvfb or Mesa's EGL, or run with a display)")


# ----------------------------------------------------------------------------------------------
# camera
# ----------------------------------------------------------------------------------------------
def auto_camera(frames, size=(640, 480), fov: float = 30.0, margin: float = 1.12) -> dict:
    """Front camera (on +Z, looking at -Z, Y up) that fits the bounding box of all frames.

    Returns ``{"eye", "center", "up", "fov"}`` (fov = vertical field of view in degrees).
    """
    a = _check_frames(frames)
    w, h = _check_size(size)
    lo = a.min(axis=(0, 1))
    hi = a.max(axis=(0, 1))
    center = (lo + hi) / 2.0
    half = np.maximum((hi - lo) / 2.0, 1e-6)
    ty = np.tan(np.radians(fov) / 2.0)
    tx = ty * w / h
    dist = half[2] + margin * max(half[1] / ty, half[0] / tx, 1e-3)
    eye = center + np.array([0.0, 0.0, dist])
    return {"eye": eye, "center": center, "up": np.array([0.0, 1.0, 0.0]), "fov": float(fov)}


def _check_camera(camera, frames, size) -> dict:
    if camera is None:
        return auto_camera(frames, size)
    if not isinstance(camera, Mapping) or "eye" not in camera or "center" not in camera:
        raise ValueError("camera: expected a mapping with 'eye' and 'center' (and optional 'up', 'fov'), "
                         f"got {camera!r}")
    eye = np.asarray(camera["eye"], dtype=np.float64)
    center = np.asarray(camera["center"], dtype=np.float64)
    up = np.asarray(camera.get("up", (0.0, 1.0, 0.0)), dtype=np.float64)
    fov = float(camera.get("fov", 30.0))
    for nm, v in (("eye", eye), ("center", center), ("up", up)):
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"camera['{nm}']: expected 3 finite numbers, got {camera[nm] if nm in camera else v!r}")
    f = center - eye
    if np.linalg.norm(f) < 1e-9:
        raise ValueError("camera: eye and center coincide")
    if np.linalg.norm(np.cross(f, up)) < 1e-9 * np.linalg.norm(f) * max(np.linalg.norm(up), 1e-12):
        raise ValueError("camera: 'up' is parallel to the viewing direction (or zero)")
    if not 5.0 <= fov <= 90.0:
        raise ValueError(f"camera['fov']: vertical field of view must be in [5, 90] degrees, got {fov}")
    return {"eye": eye, "center": center, "up": up, "fov": fov}


def _extrinsic(cam: dict) -> np.ndarray:
    """World -> camera (OpenCV axes: x right, y down, z forward)."""
    f = cam["center"] - cam["eye"]
    f = f / np.linalg.norm(f)
    r = np.cross(f, cam["up"])
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ cam["eye"]
    return E


def _apply_camera(vis, cam: dict, width: int, height: int, frames: np.ndarray) -> None:
    o3d = _o3d()
    ctr = vis.get_view_control()
    params = o3d.camera.PinholeCameraParameters()
    fy = (height / 2.0) / np.tan(np.radians(cam["fov"]) / 2.0)
    params.intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, fy, fy, width / 2.0 - 0.5,
                                                         height / 2.0 - 0.5)
    params.extrinsic = _extrinsic(cam)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        ok = ctr.convert_from_pinhole_camera_parameters(params, allow_arbitrary=True)
    if not ok:  # pragma: no cover - depends on the Open3D build
        f = cam["center"] - cam["eye"]
        ctr.set_lookat(cam["center"])
        ctr.set_front(-f / np.linalg.norm(f))
        ctr.set_up(cam["up"])
    near, far = _clip_planes(cam, frames)
    ctr.set_constant_z_near(near)
    ctr.set_constant_z_far(far)


def _clip_planes(cam: dict, frames: np.ndarray) -> tuple[float, float]:
    """Fixed near/far planes that hold the whole animation wherever it moves."""
    lo = frames.min(axis=(0, 1))
    hi = frames.max(axis=(0, 1))
    radius = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-3)
    dist = float(np.linalg.norm((lo + hi) / 2.0 - cam["eye"]))
    return max(dist - 1.5 * radius, dist * 1e-3, 1e-4), dist + 1.5 * radius


# ----------------------------------------------------------------------------------------------
# scene (legacy visualizer)
# ----------------------------------------------------------------------------------------------
class _Scene:
    """The Open3D geometries of one animation, updated in place frame by frame."""

    def __init__(self, frames, faces, colors, skel, lines):
        o3d = _o3d()
        self.frames, self.faces, self.colors, self.skel, self.lines = frames, faces, colors, skel, lines
        n = frames.shape[1]
        if faces is not None:
            g = o3d.geometry.TriangleMesh()
            g.vertices = o3d.utility.Vector3dVector(frames[0])
            g.triangles = o3d.utility.Vector3iVector(faces.astype(np.int32))
            g.vertex_colors = o3d.utility.Vector3dVector(np.tile(MESH_COLOR, (n, 1)))
            g.compute_vertex_normals()
            self.is_mesh = True
        else:
            g = o3d.geometry.PointCloud()
            g.points = o3d.utility.Vector3dVector(frames[0])
            g.colors = o3d.utility.Vector3dVector(np.tile(POINT_COLOR, (n, 1)))
            self.is_mesh = False
        self.geom = g
        self._verts = np.asarray(g.vertices if self.is_mesh else g.points)
        self._flip = 1.0
        if self.is_mesh:  # inside-out triangle winding: light the outside anyway
            nrm = np.asarray(g.vertex_normals)
            if float(np.sum(nrm * (frames[0] - frames[0].mean(axis=0)))) < 0:
                self._flip = -1.0
        self._cols = np.asarray(g.vertex_colors if self.is_mesh else g.colors)
        self.lineset = None
        if skel is not None and len(lines):
            ls = o3d.geometry.LineSet()
            ls.points = o3d.utility.Vector3dVector(skel[0])
            ls.lines = o3d.utility.Vector2iVector(lines)
            ls.colors = o3d.utility.Vector3dVector(np.tile(SKELETON_COLOR, (len(lines), 1)))
            self.lineset = ls
            self._joints = np.asarray(ls.points)

    def add_to(self, vis, show_skeleton: bool = True) -> None:
        o3d = _o3d()
        # bounding box of the whole animation, so the view fits every frame, then removed
        lo = self.frames.min(axis=(0, 1))
        hi = self.frames.max(axis=(0, 1))
        box = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.stack([lo, hi])))
        vis.add_geometry(box)
        vis.add_geometry(self.geom, reset_bounding_box=False)
        if self.lineset is not None and show_skeleton:
            vis.add_geometry(self.lineset, reset_bounding_box=False)
        vis.remove_geometry(box, reset_bounding_box=False)

    def set_frame(self, vis, i: int, colors: np.ndarray | None = None, skeleton: bool = True) -> None:
        """Show frame i (colors: (n, 3) base colours overriding the animation's own)."""
        self._verts[:] = self.frames[i]
        if colors is None:
            if self.colors is None:
                colors = MESH_COLOR if self.is_mesh else POINT_COLOR
            else:
                colors = self.colors if self.colors.ndim == 2 else self.colors[i]
        if self.is_mesh:
            self.geom.compute_vertex_normals()
            self._cols[:] = np.asarray(colors) * _shade(self._flip * np.asarray(self.geom.vertex_normals))[:, None]
        else:
            self._cols[:] = colors
        vis.update_geometry(self.geom)
        if self.lineset is not None and skeleton:
            self._joints[:] = self.skel[i]
            vis.update_geometry(self.lineset)


_KEY_LIGHT = np.array([-0.35, 0.55, 0.8]) / np.linalg.norm([-0.35, 0.55, 0.8])
_FILL_LIGHT = np.array([0.6, 0.2, -0.75]) / np.linalg.norm([0.6, 0.2, -0.75])


def _shade(normals: np.ndarray) -> np.ndarray:
    """Lambert shading with a fixed world light: key from the front-upper-left, a weak fill from the back."""
    return np.clip(0.32 + 0.68 * np.maximum(normals @ _KEY_LIGHT, 0.0)
                   + 0.22 * np.maximum(normals @ _FILL_LIGHT, 0.0), 0.0, 1.0)


def _setup_render_options(vis, background, point_size: float) -> None:
    ro = vis.get_render_option()
    ro.background_color = np.asarray(background, dtype=np.float64)
    ro.point_size = float(point_size)
    ro.light_on = False  # lighting is baked into the vertex colours (_shade), identical in every backend
    ro.mesh_show_back_face = True
    ro.line_width = 2.0


def _capture(vis, do_render: bool = True) -> np.ndarray:
    buf = np.asarray(vis.capture_screen_float_buffer(do_render=do_render))
    return (np.clip(buf, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------------------------
def render_frames(frames, faces=None, *, colors=None, skeleton_frames=None, parents=None,
                  size: Sequence[int] = (640, 480), camera: Mapping | None = None,
                  point_size: float = 2.0, background=(1.0, 1.0, 1.0),
                  backend: str = "auto") -> np.ndarray:
    """Render an animation to RGB images.

    frames: (F, n, 3) vertex/point positions ((n, 3) = one frame). faces: (m, 3) triangles, or None
    for a point cloud. colors: (n, 3) or (F, n, 3) in [0, 1] (or uint8). skeleton_frames: (F, B, 3)
    joint positions drawn as lines to ``parents`` (B,) (-1 = root). camera: None (front view fitting
    the whole animation, fixed over frames; see :func:`auto_camera`) or ``{"eye", "center", "up",
    "fov"}``. backend: "auto" (legacy visualizer, then Filament off-screen), "legacy" or "offscreen".
    Returns (F, H, W, 3) uint8.
    """
    a = _check_frames(frames)
    F, n = a.shape[:2]
    f = _check_faces(faces, n)
    c = _check_colors(colors, F, n)
    skel, lines = _check_skeleton(skeleton_frames, parents, F)
    w, h = _check_size(size)
    cam = _check_camera(camera, a, (w, h))
    bg = _check_rgb(background, "background")
    ps = float(point_size)
    if not (np.isfinite(ps) and 0 < ps <= 100):
        raise ValueError(f"point_size: expected a number in (0, 100], got {point_size!r}")
    if backend not in ("auto", "legacy", "offscreen"):
        raise ValueError(f"backend: expected 'auto', 'legacy' or 'offscreen', got {backend!r}")
    if backend == "offscreen":
        return _render_offscreen(a, f, c, skel, lines, w, h, cam, ps, bg)
    try:
        return _render_legacy(a, f, c, skel, lines, w, h, cam, ps, bg)
    except RenderError as e:
        if backend == "legacy":
            raise
        import warnings
        warnings.warn(f"{e}; falling back to Open3D's OffscreenRenderer (slower; it has been seen to hang "
                      "on Mesa lavapipe)", RuntimeWarning, stacklevel=2)
        return _render_offscreen(a, f, c, skel, lines, w, h, cam, ps, bg)


def _render_legacy(a, f, c, skel, lines, w, h, cam, ps, bg) -> np.ndarray:
    o3d = _o3d()
    out = np.empty((a.shape[0], h, w, 3), dtype=np.uint8)
    with contextlib.ExitStack() as stack:
        vis = o3d.visualization.Visualizer()
        _create_window(vis, stack, title="o3dskin render", width=w, height=h, visible=False)
        stack.callback(vis.destroy_window)
        _setup_render_options(vis, bg, ps)
        scene = _Scene(a, f, c, skel, lines)
        scene.add_to(vis)
        _apply_camera(vis, cam, w, h, a)
        fast = None  # read the frame drawn by update_renderer (EGL off-screen) or render again (X window)
        for i in range(a.shape[0]):
            scene.set_frame(vis, i)
            vis.poll_events()
            if fast is None:
                vis.update_renderer()
                drawn = _capture(vis, do_render=False)
                img = _capture(vis, do_render=True)
                fast = drawn.shape == img.shape and int(np.abs(drawn.astype(np.int16) - img).max()) <= 2
            elif fast:
                vis.update_renderer()
                img = _capture(vis, do_render=False)
            else:
                img = _capture(vis, do_render=True)
            if img.shape != (h, w, 3):  # pragma: no cover - window manager resized us
                raise RenderError(f"the visualizer rendered {img.shape[1]}x{img.shape[0]}, asked {w}x{h}")
            out[i] = img
    return out


def _render_offscreen(a, f, c, skel, lines, w, h, cam, ps, bg) -> np.ndarray:
    """Fallback: Filament ``OffscreenRenderer`` (Vulkan/lavapipe or EGL; ~0.2 s per frame on a CPU)."""
    o3d = _o3d()
    rendering = o3d.visualization.rendering
    try:
        r = rendering.OffscreenRenderer(w, h)
    except Exception as e:  # pragma: no cover - depends on the machine
        raise RenderError(f"Open3D OffscreenRenderer could not start: {e}") from e
    out = np.empty((a.shape[0], h, w, 3), dtype=np.uint8)
    try:
        r.scene.set_background([*bg, 1.0])
        r.scene.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS, (0.3, -0.6, -0.75))
        mat = rendering.MaterialRecord()
        mat.shader = "defaultUnlit"  # shading is baked into the vertex colours
        mat.point_size = ps
        lmat = rendering.MaterialRecord()
        lmat.shader = "unlitLine"
        lmat.line_width = 2.0
        scene = _Scene(a, f, c, skel, lines)
        near, far = _clip_planes(cam, a)
        r.setup_camera(cam["fov"], cam["center"].astype(np.float32), cam["eye"].astype(np.float32),
                       cam["up"].astype(np.float32), near, far)

        class _Adapter:  # lets _Scene.set_frame drive the Filament scene
            def update_geometry(self, g):
                pass

        for i in range(a.shape[0]):
            scene.set_frame(_Adapter(), i)
            for name in ("body", "skeleton"):
                if r.scene.has_geometry(name):
                    r.scene.remove_geometry(name)
            r.scene.add_geometry("body", scene.geom, mat)
            if scene.lineset is not None:
                r.scene.add_geometry("skeleton", scene.lineset, lmat)
            out[i] = np.asarray(r.render_to_image())[..., :3]
    finally:
        del r
    return out


# ----------------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------------
def _check_images(images) -> np.ndarray:
    try:
        a = np.asarray(images) if not isinstance(images, (list, tuple)) else np.stack(
            [np.asarray(im) for im in images])
    except ValueError as e:
        raise ValueError(f"images: frames differ in shape ({e})") from None
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] not in (3, 4) or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] == 0:
        raise ValueError(f"images: expected (F, H, W, 3) RGB images, got shape {a.shape}")
    a = a[..., :3]
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"images: expected numbers, got dtype {a.dtype}")
        af = a.astype(np.float64)
        if not np.all(np.isfinite(af)):
            raise ValueError("images: contains NaN or infinite values")
        if np.issubdtype(a.dtype, np.floating):
            af = af * 255.0
        a = (np.clip(af, 0, 255) + 0.5).astype(np.uint8)
    return np.ascontiguousarray(a)


def save_animation(images, path: str | os.PathLike, fps: float = 30) -> str:
    """Write images (F, H, W, 3) to ``path``: ``.gif`` (looping), ``.png`` (frame 0) or ``.mp4``.

    uint8 or float in [0, 1]. The file appears whole or not at all (temp file + rename).
    GIF frame delays are in 1/100 s, and Pillow merges identical consecutive frames.
    Returns the path written.
    """
    a = _check_images(images)
    fps = float(fps)
    if not (np.isfinite(fps) and 0 < fps <= 1000):
        raise ValueError(f"fps: expected a positive number, got {fps!r}")
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".png", ".mp4"):
        raise ValueError(f"{path}: unsupported animation format {ext or '(none)'!r}; use .gif, .png or .mp4")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{path}: folder {folder} does not exist")
    iio = require_mp4(path) if ext == ".mp4" else None
    from ._io import atomic_output

    with atomic_output(path) as tmp:
        if ext == ".png":
            from PIL import Image
            Image.fromarray(a[0]).save(tmp, format="PNG")
        elif ext == ".gif":
            _write_gif(a, tmp, fps)
        else:
            _write_mp4(a, tmp, fps, iio)
    return path


def require_mp4(path):
    """``imageio.v2`` if the optional mp4 writer is installed, else a clear RenderError naming ``path``."""
    try:
        import imageio.v2 as iio
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise RenderError(f"{path}: writing .mp4 needs imageio and imageio-ffmpeg; install the mp4 extra: "
                          "pip install o3dskin[mp4]  (or write a .gif)") from None
    return iio


def _write_gif(a: np.ndarray, path: str, fps: float) -> None:
    from PIL import Image
    # one palette for the whole animation (no flicker), from up to 16 frames spread over it
    pick = np.unique(np.linspace(0, len(a) - 1, min(len(a), 16)).round().astype(int))
    sample = a[pick]
    step = max(1, int(np.ceil(np.sqrt(sample.shape[1] * sample.shape[2] * len(pick) / 1_000_000))))
    mosaic = np.concatenate(list(sample[:, ::step, ::step]), axis=0)
    pal = Image.fromarray(np.ascontiguousarray(mosaic)).quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    ims = [Image.fromarray(f).quantize(palette=pal, dither=Image.Dither.NONE) for f in a]
    ims[0].save(path, format="GIF", save_all=True, append_images=ims[1:], loop=0,
                duration=max(10, int(round(1000.0 / fps))), disposal=1, optimize=False)


def _write_mp4(a: np.ndarray, path: str, fps: float, iio) -> None:
    H, W = a.shape[1:3]
    ph, pw = H % 2, W % 2  # yuv420p wants even sizes
    if ph or pw:
        a = np.pad(a, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
    writer = iio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                            pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
    try:
        for f in a:
            writer.append_data(f)
    finally:
        writer.close()


# ----------------------------------------------------------------------------------------------
# colours
# ----------------------------------------------------------------------------------------------
_VIRIDIS = np.array([[0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530],
                     [0.207, 0.372, 0.553], [0.164, 0.471, 0.558], [0.128, 0.567, 0.551],
                     [0.135, 0.659, 0.518], [0.267, 0.749, 0.441], [0.478, 0.821, 0.318],
                     [0.741, 0.873, 0.150], [0.993, 0.906, 0.144]])
_COOLWARM = np.array([[0.230, 0.299, 0.754], [0.865, 0.865, 0.865], [0.706, 0.016, 0.150]])


def _lut(anchors: np.ndarray, size: int = 256) -> np.ndarray:
    t = np.linspace(0.0, 1.0, size)
    x = np.linspace(0.0, 1.0, len(anchors))
    return np.stack([np.interp(t, x, anchors[:, k]) for k in range(3)], axis=1)


_LUTS = {"viridis": _lut(_VIRIDIS), "coolwarm": _lut(_COOLWARM)}


def _weights_matrix(weights):
    try:
        import scipy.sparse as sp
    except ImportError:  # pragma: no cover
        sp = None
    if sp is not None and sp.issparse(weights):
        W = sp.csr_matrix(weights)
    else:
        W = np.asarray(weights, dtype=np.float64)
        if W.ndim != 2:
            raise ValueError(f"weights: expected shape (n, B), got {W.shape}")
    if W.shape[0] == 0 or W.shape[1] == 0:
        raise ValueError(f"weights: empty (shape {W.shape})")
    data = W.data if not isinstance(W, np.ndarray) else W
    if not np.all(np.isfinite(data)):
        raise ValueError("weights: contains NaN or infinite values")
    return W


def weight_colors(weights, bone: int, cmap: str = "viridis") -> np.ndarray:
    """(n, 3) colours of one bone's weights (n, B) (dense or sparse): 0 -> dark, 1 -> bright.

    cmap: "viridis" (dark purple -> yellow) or "coolwarm" (blue -> grey -> red).
    """
    W = _weights_matrix(weights)
    B = W.shape[1]
    if isinstance(bone, bool) or not isinstance(bone, (int, np.integer)) or not -B <= bone < B:
        raise ValueError(f"bone: expected an index in [0, {B - 1}], got {bone!r}")
    if cmap not in _LUTS:
        raise ValueError(f"cmap: expected one of {sorted(_LUTS)}, got {cmap!r}")
    col = W[:, int(bone)]
    col = np.asarray(col.toarray() if hasattr(col, "toarray") else col, dtype=np.float64).ravel()
    lut = _LUTS[cmap]
    idx = np.round(np.clip(col, 0.0, 1.0) * (len(lut) - 1)).astype(np.int64)
    return lut[idx]


def _hsv_to_rgb(h, s, v) -> np.ndarray:
    h = np.asarray(h, dtype=np.float64) % 1.0
    s = np.broadcast_to(np.asarray(s, dtype=np.float64), h.shape)
    v = np.broadcast_to(np.asarray(v, dtype=np.float64), h.shape)
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([np.stack(x, -1) for x in
                      ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], 0)
    return table[i, np.arange(h.size).reshape(h.shape)]


def bone_palette(B: int) -> np.ndarray:
    """(B, 3) distinct, deterministic colours (golden-ratio hues, alternating brightness)."""
    k = np.arange(int(B))
    return _hsv_to_rgb(k * 0.6180339887498949 + 0.05, np.where(k % 3 == 2, 0.45, 0.75),
                       np.where(k % 2 == 1, 0.72, 0.95))


def segment_colors(weights) -> np.ndarray:
    """(n, 3) colours by dominant bone (argmax of each row of weights (n, B)); all-zero rows are grey."""
    W = _weights_matrix(weights)
    arg = np.asarray(W.argmax(axis=1)).ravel()
    mx = np.asarray(W.max(axis=1).toarray() if hasattr(W, "toarray") else W.max(axis=1)).ravel()
    out = bone_palette(W.shape[1])[arg]
    out[mx <= 0] = 0.5
    return out


# ----------------------------------------------------------------------------------------------
# interactive viewer
# ----------------------------------------------------------------------------------------------
VIEW_KEYS_HELP = """o3dskin viewer keys:
  space        play / pause
  right / N    next frame          left / P   previous frame
  ] / [        +10 / -10 frames
  K            show / hide skeleton lines
  B            next bone for the weight colours (prints its name)
  C            weight colours on / off      G   dominant-bone segment colours on / off
  W            wireframe (Open3D)           L   lighting (Open3D)    +/-  point size (Open3D)
  Q / Esc      quit
  mouse: left drag rotate, wheel zoom, shift+drag roll, ctrl+drag pan"""

_KEY_SPACE, _KEY_ESC, _KEY_RIGHT, _KEY_LEFT = 32, 256, 262, 263


def view(frames, faces=None, *, fps: float = 30, skeleton_frames=None, parents=None, weights=None,
         bone_names: Sequence[str] | None = None, colors=None, title: str = "o3dskin",
         size: Sequence[int] = (1024, 768), point_size: float = 3.0,
         screenshot: str | os.PathLike | None = None, frames_to_run: int | None = None) -> None:
    """Interactive Open3D player for an animation (see :data:`VIEW_KEYS_HELP` for the keys).

    With ``screenshot=PATH`` it plays ``frames_to_run`` frames (default 1) as fast as it can, saves a
    PNG of the window to PATH and closes (for tests and scripted captures); with no display it then
    renders off-screen. Without ``screenshot`` a display is needed.
    """
    o3d = _o3d()
    a = _check_frames(frames)
    F, n = a.shape[:2]
    f = _check_faces(faces, n)
    base = _check_colors(colors, F, n)
    skel, lines = _check_skeleton(skeleton_frames, parents, F)
    w, h = _check_size(size)
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a positive number, got {fps!r}")
    W = None
    if weights is not None:
        W = _weights_matrix(weights)
        if W.shape[0] != n:
            raise ValueError(f"weights: has {W.shape[0]} rows, the animation has {n} vertices")
        if bone_names is not None and len(bone_names) != W.shape[1]:
            raise ValueError(f"bone_names: {len(bone_names)} names for {W.shape[1]} bones")
    if screenshot is not None:
        screenshot = os.fspath(screenshot)
        if os.path.splitext(screenshot)[1].lower() != ".png":
            raise ValueError(f"screenshot: {screenshot}: expected a .png path")
        frames_to_run = 1 if frames_to_run is None else int(frames_to_run)
        if frames_to_run < 0:
            raise ValueError(f"frames_to_run: expected >= 0, got {frames_to_run}")
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if screenshot is None and not has_display:
        raise RenderError("view needs a screen (DISPLAY is not set); use `render_frames`/`o3dskin render` "
                          "to make a GIF or MP4 instead")

    st = {"i": 0, "playing": True, "quit": False, "skeleton": skel is not None and len(lines) > 0,
          "bone": 0, "mode": "plain", "dirty": True}
    names = list(bone_names) if bone_names is not None else None

    def bone_label(b: int) -> str:
        return f"{b}: {names[b]}" if names is not None else f"bone {b}"

    def current_colors():
        if st["mode"] == "weights":
            return weight_colors(W, st["bone"])
        if st["mode"] == "segments":
            return segment_colors(W)
        return None  # the animation's own colours

    with contextlib.ExitStack() as stack:
        vis = o3d.visualization.VisualizerWithKeyCallback()
        _create_window(vis, stack, title=title, width=w, height=h, visible=has_display)
        stack.callback(vis.destroy_window)
        _setup_render_options(vis, (1.0, 1.0, 1.0), point_size)
        scene = _Scene(a, f, base, skel, lines)
        scene.add_to(vis, show_skeleton=st["skeleton"])
        _apply_camera(vis, auto_camera(a, (w, h)), w, h, a)

        def refresh(v=None):
            scene.set_frame(vis, st["i"], colors=current_colors(), skeleton=st["skeleton"])
            return False

        def step(k):
            def cb(v):
                st["playing"] = False
                st["i"] = (st["i"] + k) % F
                return refresh()
            return cb

        def toggle_play(v):
            st["playing"] = not st["playing"]
            print("play" if st["playing"] else f"pause at frame {st['i']}", flush=True)
            return False

        def toggle_skeleton(v):
            if scene.lineset is None:
                print("no skeleton", flush=True)
                return False
            st["skeleton"] = not st["skeleton"]
            if st["skeleton"]:
                vis.add_geometry(scene.lineset, reset_bounding_box=False)
            else:
                vis.remove_geometry(scene.lineset, reset_bounding_box=False)
            return refresh()

        def next_bone(v):
            if W is None:
                print("no weights given", flush=True)
                return False
            st["bone"] = (st["bone"] + 1) % W.shape[1] if st["mode"] == "weights" else st["bone"]
            st["mode"] = "weights"
            print(f"weights of {bone_label(st['bone'])}", flush=True)
            return refresh()

        def toggle_mode(mode):
            def cb(v):
                if W is None:
                    print("no weights given", flush=True)
                    return False
                st["mode"] = "plain" if st["mode"] == mode else mode
                if st["mode"] == "weights":
                    print(f"weights of {bone_label(st['bone'])}", flush=True)
                return refresh()
            return cb

        def quit_(v):
            st["quit"] = True
            return False

        for key, cb in ((_KEY_SPACE, toggle_play), (_KEY_RIGHT, step(1)), (ord("N"), step(1)),
                        (_KEY_LEFT, step(-1)), (ord("P"), step(-1)), (ord("]"), step(10)),
                        (ord("["), step(-10)), (ord("K"), toggle_skeleton), (ord("B"), next_bone),
                        (ord("C"), toggle_mode("weights")), (ord("G"), toggle_mode("segments")),
                        (ord("Q"), quit_), (_KEY_ESC, quit_)):
            vis.register_key_callback(key, cb)

        print(VIEW_KEYS_HELP, flush=True)
        refresh()
        period = 1.0 / fps
        t_next = time.perf_counter() + period
        ran = 0
        while not st["quit"]:
            if not vis.poll_events():
                break
            now = time.perf_counter()
            if st["playing"] and (screenshot is not None or now >= t_next):
                if screenshot is not None and ran >= frames_to_run:
                    break
                st["i"] = (st["i"] + 1) % F
                refresh()
                ran += 1
                t_next = max(t_next + period, now)
            vis.update_renderer()
            if screenshot is None:
                time.sleep(min(0.005, max(0.0, t_next - time.perf_counter())))
        if screenshot is not None:
            img = _capture(vis)
            save_animation(img, screenshot)
