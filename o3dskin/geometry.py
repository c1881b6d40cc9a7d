"""Geometry input hygiene: load anything, hand clean numpy to the rest of the library.

Everything downstream (spectral bases, functional maps, weight transfer) receives a :class:`Shape`
that went through :func:`clean`:

* finite float64 points, in **metres** (Y up, feet on y = 0 is *not* enforced here — only the unit
  check is: a body taller than 10 units is refused unless ``scale=`` rescales it);
* no duplicate vertices (merged with a tolerance relative to the bounding-box diagonal), no
  unreferenced vertices, no degenerate or duplicate faces;
* one main body: connected parts that touch or nearly touch (modular characters, clothes, a separate head)
  are kept together; tiny parts (eyes, teeth) and floating islands (scan noise) are dropped and reported;
  a second *large* body apart from the first raises ``"two separate bodies?"`` unless ``keep='all'``.
  A kept body made of several parts is a disconnected mesh: :func:`o3dskin.basis.compute_basis` handles
  it (``report['parts_kept']``);
* unit normals pointing **outward** (meshes: faces re-oriented so the signed volume is positive, vertex
  normals from faces; point clouds: Open3D estimate + consistent tangent-plane orientation + a global
  outward vote).

``Shape.index_map`` (kept point -> index in the user's input) and ``Shape.inverse_map`` (input point ->
kept point; merged duplicates map to their representative, dropped islands to the nearest kept point,
dropped non-finite points to -1) let callers scatter results back onto the user's original vertices:
``shape.scatter_to_input(values)``.

Errors are :class:`GeometryError` (a ``ValueError``) naming the input and the problem.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


__all__ = [
    "GeometryError", "GeometryFileNotFoundError", "Shape", "load_geometry", "as_shape", "clean",
    "units_hint", "farthest_point_sample", "vertex_normals", "face_normals", "vertex_areas", "midpoint_subdivision",
    "mesh_components", "point_cloud_components", "estimate_point_normals", "orient_normals",
    "outside_evidence", "median_spacing",
    "SUPPORTED_EXTENSIONS",
]

MESH_EXTENSIONS = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")
GLTF_EXTENSIONS = (".glb", ".gltf")
POINT_EXTENSIONS = (".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
ARRAY_EXTENSIONS = (".npy", ".npz")
SUPPORTED_EXTENSIONS = MESH_EXTENSIONS + POINT_EXTENSIONS + ARRAY_EXTENSIONS

#: largest bounding-box side (in input units) accepted as metres by :func:`clean`
MAX_METRES = 10.0


class GeometryError(ValueError):
    """Bad geometry input (unreadable file, empty, NaN, degenerate, several bodies, wrong units...)."""


class GeometryFileNotFoundError(GeometryError, FileNotFoundError):
    """The geometry file does not exist."""


# ----------------------------------------------------------------------------------------------
# Shape
# ----------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Shape:
    """A point set, optionally with triangles, plus bookkeeping back to the user's input.

    Attributes
    ----------
    points : (n, 3) float64
    faces : (m, 3) int64, ``(0, 3)`` for a point cloud
    normals : (n, 3) float64 unit normals or None (``clean`` always fills them, outward)
    colors : (n, 3) float64 in [0, 1] or None
    index_map : (n,) int64, index of each point in the user's original input
    inverse_map : (n_input,) int64, kept index of each input point (-1: dropped without a substitute)
    report : dict of what was fixed / dropped (JSON-friendly scalars and short lists)
    name : where it came from (file name or type), used in error messages
    """

    points: np.ndarray
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    index_map: np.ndarray | None = None
    inverse_map: np.ndarray | None = None
    report: dict = field(default_factory=dict)
    name: str = "shape"

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.dtype == object or not np.issubdtype(pts.dtype, np.number):
            raise GeometryError(f"{self.name}: points must be numeric, got dtype {pts.dtype}")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise GeometryError(f"{self.name}: expected (n, 3) points, got shape {pts.shape}")
        self.points = np.ascontiguousarray(pts, dtype=np.float64)
        n = len(self.points)
        f = np.asarray(self.faces) if self.faces is not None else np.zeros((0, 3), np.int64)
        if f.size == 0:
            f = np.zeros((0, 3), np.int64)
        if f.ndim != 2 or f.shape[1] != 3:
            raise GeometryError(f"{self.name}: expected (m, 3) triangle indices, got faces of shape {f.shape}"
                                " (quads/polygons must be triangulated first)")
        if not np.issubdtype(f.dtype, np.integer):
            if not (np.issubdtype(f.dtype, np.floating) and np.all(np.isfinite(f)) and np.all(f == np.round(f))):
                raise GeometryError(f"{self.name}: face indices must be integers, got dtype {f.dtype}")
        f = np.ascontiguousarray(f, dtype=np.int64)
        if f.size and (f.min() < 0 or f.max() >= n):
            raise GeometryError(f"{self.name}: face indices out of range [0, {n}) (min {f.min()}, max {f.max()})")
        self.faces = f
        for attr in ("normals", "colors"):
            a = getattr(self, attr)
            if a is not None:
                a = np.asarray(a, dtype=np.float64)
                if a.size == 0:
                    a = None
                elif a.shape != (n, 3):
                    raise GeometryError(f"{self.name}: {attr} must have shape ({n}, 3), got {a.shape}")
                setattr(self, attr, a)
        if self.index_map is None:
            self.index_map = np.arange(n, dtype=np.int64)
        else:
            self.index_map = np.asarray(self.index_map, dtype=np.int64)
            if self.index_map.shape != (n,):
                raise GeometryError(f"{self.name}: index_map must have shape ({n},), got {self.index_map.shape}")
        if self.inverse_map is None:
            m = int(self.index_map.max()) + 1 if n else 0
            inv = np.full(m, -1, np.int64)
            inv[self.index_map] = np.arange(n)
            self.inverse_map = inv
        else:
            self.inverse_map = np.asarray(self.inverse_map, dtype=np.int64)

    # -- basic properties ----------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def is_mesh(self) -> bool:
        """True when the shape has triangles."""
        return self.faces.shape[0] > 0

    @property
    def n_input(self) -> int:
        """Number of points of the user's original input."""
        return int(self.inverse_map.shape[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return _lo_hi(self.points)

    @property
    def diagonal(self) -> float:
        """Length of the axis-aligned bounding-box diagonal."""
        if self.n_points == 0:
            return 0.0
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    def scatter_to_input(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Per-point ``values`` (n, ...) -> (n_input, ...) in the user's input order.

        Merged duplicates get their representative's value, dropped islands their nearest kept point's,
        points dropped without a substitute (non-finite) get ``fill``.
        """
        values = np.asarray(values)
        if values.shape[0] != self.n_points:
            raise ValueError(f"scatter_to_input: expected {self.n_points} rows, got {values.shape[0]}")
        inv = self.inverse_map
        out = values[np.maximum(inv, 0)]
        bad = inv < 0
        if np.any(bad):
            out = out.astype(np.result_type(out.dtype, np.asarray(fill).dtype), copy=False)
            out[bad] = fill
        return out

    def to_open3d(self):
        """An ``open3d.geometry.TriangleMesh`` (meshes) or ``PointCloud`` (points) copy."""
        from ._lazy import open3d
        o3d = open3d()
        if self.is_mesh:
            g = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.points),
                                          o3d.utility.Vector3iVector(self.faces.astype(np.int32)))
            if self.normals is not None:
                g.vertex_normals = o3d.utility.Vector3dVector(self.normals)
            if self.colors is not None:
                g.vertex_colors = o3d.utility.Vector3dVector(np.clip(self.colors, 0, 1))
            return g
        g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        if self.normals is not None:
            g.normals = o3d.utility.Vector3dVector(self.normals)
        if self.colors is not None:
            g.colors = o3d.utility.Vector3dVector(np.clip(self.colors, 0, 1))
        return g

    def copy(self) -> "Shape":
        return replace(self, points=self.points.copy(), faces=self.faces.copy(),
                       normals=None if self.normals is None else self.normals.copy(),
                       colors=None if self.colors is None else self.colors.copy(),
                       index_map=self.index_map.copy(), inverse_map=self.inverse_map.copy(),
                       report=dict(self.report))

    def __repr__(self) -> str:
        kind = f"mesh, {self.n_faces} faces" if self.is_mesh else "point cloud"
        return f"Shape({self.name!r}: {self.n_points} points, {kind})"


# ----------------------------------------------------------------------------------------------
# loading / conversion
# ----------------------------------------------------------------------------------------------
def _quiet_o3d():
    from ._lazy import open3d
    o3d = open3d()
    return o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)


def _first_key(d, keys):
    for k in keys:
        if k in d:
            return k
    return None


def _fan_triangulate(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Polygons given as a flat index array + per-polygon vertex counts -> (m, 3) fan triangles."""
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    first = np.repeat(starts, ntri)
    j = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    return np.stack([flat[first], flat[first + j], flat[first + j + 1]], axis=1)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply_points(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None] | None:
    """(points, normals or None, colours in [0, 1] or None) of a binary little-endian PLY point cloud — one
    ``vertex`` element of scalar properties with ``x y z`` (optional ``nx ny nz``, ``red green blue``), any other
    element empty — read with NumPy alone (no Open3D import: the command line starts cleaning a point cloud while
    Open3D loads). None for anything else (meshes, ASCII, big-endian, list properties): the caller reads those
    with Open3D. The same arrays as Open3D's ``read_point_cloud``."""
    try:
        with open(path, "rb") as fh:
            if fh.readline().strip() != b"ply":
                return None
            fmt, elements = None, []
            for _ in range(10_000):
                line = fh.readline()
                if not line:
                    return None
                words = line.decode("ascii", errors="replace").split()
                if not words or words[0] in ("comment", "obj_info"):
                    continue
                if words[0] == "format":
                    fmt = words[1:2]
                elif words[0] == "element" and len(words) == 3:
                    elements.append((words[1], int(words[2]), []))
                elif words[0] == "property" and elements:
                    if len(elements) > 1:  # (another element's: it must be empty, whatever its properties)
                        continue
                    if len(words) != 3 or words[1] not in _PLY_TYPES:
                        return None  # (a list property of the vertices, or an unknown type)
                    elements[-1][2].append((words[2], "<" + _PLY_TYPES[words[1]]))
                elif words[0] == "end_header":
                    break
                else:
                    return None
            else:
                return None
            if fmt != ["binary_little_endian"] or not elements or elements[0][0] != "vertex" \
                    or any(count for _, count, _ in elements[1:]):
                return None
            _, n, props = elements[0]
            names = [nm for nm, _ in props]
            if len(set(names)) != len(names) or not {"x", "y", "z"} <= set(names) or n <= 0:
                return None
            dt = np.dtype(props)
            data = np.fromfile(fh, dtype=dt, count=n)
    except (OSError, ValueError):
        return None
    if len(data) != n:
        return None
    points = np.stack([data[c].astype(np.float64) for c in "xyz"], axis=1)
    normals = np.stack([data[c].astype(np.float64) for c in ("nx", "ny", "nz")], axis=1) \
        if {"nx", "ny", "nz"} <= set(names) else None
    colors = None
    if {"red", "green", "blue"} <= set(names):
        kinds = {dt[c].str for c in ("red", "green", "blue")}
        if kinds == {"|u1"}:
            colors = np.stack([data[c] for c in ("red", "green", "blue")], axis=1) / 255.0
        elif kinds <= {"<f4", "<f8"}:
            colors = np.stack([data[c].astype(np.float64) for c in ("red", "green", "blue")], axis=1)
        else:
            return None  # (16-bit colours: Open3D's scaling)
    return points, normals, colors


def _read_obj(p: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Minimal Wavefront OBJ reader keeping the file's vertex order: ``v`` (with optional colours) and
    ``f`` lines (polygons fan-triangulated, ``v/vt/vn`` and negative indices accepted)."""
    text = p.read_text(encoding="utf-8", errors="replace")
    vlines, fidx, fcount, vseen = [], [], [], []
    nv = 0
    for line in text.splitlines():  # text parsing: one pass over the lines
        if line.startswith("v "):
            vlines.append(line[2:])
            nv += 1
        elif line.startswith("f "):
            toks = [int(t.split("/", 1)[0]) for t in line[2:].split()]
            fidx.extend(toks)
            fcount.append(len(toks))
            vseen.append(nv)
    if not vlines:
        return np.zeros((0, 3)), None, None
    rows = [r.split() for r in vlines]
    width = min(len(r) for r in rows)
    if width < 3:
        raise GeometryError(f"{p}: vertex lines with fewer than 3 coordinates")
    vals = np.array([r[:6] if width >= 6 else r[:3] for r in rows], dtype=np.float64)
    points = vals[:, :3]
    colors = vals[:, 3:6] if vals.shape[1] == 6 else None
    faces = None
    if fcount:
        flat = np.asarray(fidx, dtype=np.int64)
        rel = np.repeat(np.asarray(vseen, dtype=np.int64), fcount)
        flat = np.where(flat < 0, rel + flat, flat - 1)  # 1-based; negative = relative to vertices so far
        if flat.min() < 0 or flat.max() >= len(points):
            raise GeometryError(f"{p}: face indices out of range (file has {len(points)} vertices)")
        faces = _fan_triangulate(flat, np.asarray(fcount))
    return points, faces, colors


def _read_gltf(p: Path):
    """(points, faces) of a .glb/.gltf: Open3D's reader, or the rigged-glTF reader where Open3D finds no
    triangles (skinned characters, several meshes)."""
    from ._lazy import open3d
    o3d = open3d()
    m = o3d.io.read_triangle_mesh(str(p))
    if len(m.triangles):
        return np.asarray(m.vertices), np.asarray(m.triangles)
    from .gltf import read_rigged_glb

    g = read_rigged_glb(p)
    return np.asarray(g.vertices), np.asarray(g.faces, np.int64).reshape(-1, 3)


def load_geometry(path: str | os.PathLike, *, without_open3d: bool = False) -> Shape | None:
    """Read a mesh or point cloud file into a (not yet cleaned) :class:`Shape`.

    ``without_open3d=True``: only what NumPy alone reads (``.npy``, ``.npz``, a plain binary point-cloud ``.ply``);
    None, without importing Open3D, for any other file.

    Supported: ``.ply .off .stl`` (Open3D ``read_triangle_mesh``; a file without triangles is read
    as a point cloud — a plain binary one by :func:`read_ply_points`, NumPy alone, the same arrays), ``.glb .gltf`` (Open3D, else :func:`o3dskin.gltf.read_rigged_glb` for skinned files: the
    mesh in its bind pose), ``.obj`` (own reader: keeps the file's vertex order, fan-triangulates
    quads/polygons), ``.pcd .xyz .xyzn .xyzrgb .pts`` (``read_point_cloud``), ``.npy`` ((n, 3) points) and ``.npz`` (``points`` or ``vertices``, optional ``faces``, optional ``normals``).
    Coordinates are expected in metres (see :func:`clean`'s ``scale``).
    """
    p = Path(path)
    name = p.name
    if not p.exists():
        raise GeometryFileNotFoundError(f"{p}: no such file")
    if p.is_dir():
        raise GeometryError(f"{p}: is a directory, expected a mesh or point-cloud file")
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise GeometryError(f"{p}: unknown geometry extension {ext or '(none)'!r}; "
                            f"supported: {' '.join(SUPPORTED_EXTENSIONS)}")
    if p.stat().st_size == 0:
        raise GeometryError(f"{p}: file is empty (0 bytes)")

    if ext in ARRAY_EXTENSIONS:
        try:
            data = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any parse error becomes a clear message
            raise GeometryError(f"{p}: could not read as {ext} ({type(e).__name__}: {e})") from None
        if ext == ".npy":
            pts, faces, normals = data, None, None
        else:
            with data:
                kp = _first_key(data.files, ("points", "vertices", "verts", "v", "positions", "xyz"))
                if kp is None:
                    raise GeometryError(f"{p}: .npz has no 'points' or 'vertices' array (found {data.files})")
                pts = data[kp]
                kf = _first_key(data.files, ("faces", "triangles", "tris", "f"))
                faces = data[kf] if kf else None
                kn = _first_key(data.files, ("normals", "vertex_normals"))
                normals = data[kn] if kn else None
        pts = np.asarray(pts)
        if pts.size == 0:
            raise GeometryError(f"{p}: contains no points")
        shape = Shape(pts, faces, normals=normals, name=name)
        shape.report["source"] = str(p)
        return shape

    if ext == ".ply":
        fast = read_ply_points(p)  # a plain point cloud: NumPy reads it, Open3D need not be imported
        if fast is not None:
            shape = Shape(fast[0], None, normals=fast[1], colors=fast[2], name=name)
            shape.report["source"] = str(p)
            return shape
    if without_open3d:
        return None
    from ._lazy import open3d
    o3d = open3d()
    points = normals = colors = None
    faces = None
    try:
        with _quiet_o3d():
            if ext == ".obj":
                points, faces, colors = _read_obj(p)
            elif ext in GLTF_EXTENSIONS:
                points, faces = _read_gltf(p)
            elif ext in MESH_EXTENSIONS:
                m = o3d.io.read_triangle_mesh(str(p), enable_post_processing=False)
                points = np.asarray(m.vertices)
                faces = np.asarray(m.triangles)
                if len(faces) and m.has_vertex_normals():
                    normals = np.asarray(m.vertex_normals)
                if m.has_vertex_colors():
                    colors = np.asarray(m.vertex_colors)
                if len(faces) == 0:
                    faces = None
                    if ext == ".ply":
                        pc = o3d.io.read_point_cloud(str(p))
                        if len(pc.points):
                            points = np.asarray(pc.points)
                            normals = np.asarray(pc.normals) if pc.has_normals() else None
                            colors = np.asarray(pc.colors) if pc.has_colors() else None
            else:
                pc = o3d.io.read_point_cloud(str(p))
                points = np.asarray(pc.points)
                normals = np.asarray(pc.normals) if pc.has_normals() else None
                colors = np.asarray(pc.colors) if pc.has_colors() else None
    except (RuntimeError, UnicodeDecodeError, OSError, ValueError) as e:
        if isinstance(e, GeometryError):
            raise
        raise GeometryError(f"{p}: could not read ({type(e).__name__}: {e})") from None
    if points is None or len(points) == 0:
        raise GeometryError(f"{p}: could not read any points (corrupt file, unsupported {ext} variant, "
                            "or no vertices)")
    shape = Shape(points, faces, normals=normals, colors=colors, name=name)
    shape.report["source"] = str(p)
    return shape


def as_shape(obj: Any, faces: Any = None, *, name: str | None = None) -> Shape:
    """Convert ``obj`` to a :class:`Shape` (no cleaning).

    Accepts a Shape (returned as is), ``open3d.geometry.TriangleMesh`` / ``PointCloud``,
    ``open3d.t.geometry.TriangleMesh`` / ``PointCloud``, an (n, 3) array, a ``(points, faces)`` tuple,
    a dict with ``points``/``vertices`` (+ ``faces``), anything with ``.vertices`` and ``.faces``
    attributes (e.g. the body template, trimesh), or a file path (-> :func:`load_geometry`).
    """
    if isinstance(obj, Shape):
        if faces is not None:
            raise GeometryError("as_shape: faces given together with a Shape")
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return load_geometry(obj)
    try:
        from ._lazy import open3d
        o3d = open3d()
    except ImportError:  # pragma: no cover - open3d is a hard dependency
        o3d = None
    if o3d is not None:
        if isinstance(obj, o3d.geometry.TriangleMesh):
            v = np.asarray(obj.vertices)
            t = np.asarray(obj.triangles)
            nrm = np.asarray(obj.vertex_normals) if (obj.has_vertex_normals() and len(t)) else None
            col = np.asarray(obj.vertex_colors) if obj.has_vertex_colors() else None
            return Shape(v, t if len(t) else None, normals=nrm, colors=col, name=name or "TriangleMesh")
        if isinstance(obj, o3d.geometry.PointCloud):
            return Shape(np.asarray(obj.points), None,
                         normals=np.asarray(obj.normals) if obj.has_normals() else None,
                         colors=np.asarray(obj.colors) if obj.has_colors() else None,
                         name=name or "PointCloud")
        if isinstance(obj, o3d.t.geometry.TriangleMesh):
            v = obj.vertex.positions.numpy()
            t = obj.triangle.indices.numpy() if "indices" in obj.triangle else None
            nrm = obj.vertex.normals.numpy() if ("normals" in obj.vertex and t is not None and len(t)) else None
            col = obj.vertex.colors.numpy() if "colors" in obj.vertex else None
            return Shape(v, t, normals=nrm, colors=col, name=name or "t.TriangleMesh")
        if isinstance(obj, o3d.t.geometry.PointCloud):
            nrm = obj.point.normals.numpy() if "normals" in obj.point else None
            col = obj.point.colors.numpy() if "colors" in obj.point else None
            return Shape(obj.point.positions.numpy(), None, normals=nrm, colors=col,
                         name=name or "t.PointCloud")
    if isinstance(obj, dict):
        kp = _first_key(obj, ("points", "vertices", "verts", "v"))
        if kp is None:
            raise GeometryError(f"as_shape: dict has no 'points' or 'vertices' key (keys: {list(obj)})")
        kf = _first_key(obj, ("faces", "triangles", "f"))
        return Shape(obj[kp], obj[kf] if kf else faces, normals=obj.get("normals"), name=name or "dict")
    if hasattr(obj, "vertices") and hasattr(obj, "faces") and not isinstance(obj, np.ndarray):
        nrm = getattr(obj, "normals", None)
        nrm = nrm if isinstance(nrm, np.ndarray) else None
        return Shape(np.asarray(obj.vertices), np.asarray(obj.faces), normals=nrm,
                     name=name or type(obj).__name__)
    if isinstance(obj, (tuple, list)) and len(obj) == 2 and faces is None:
        a, b = obj
        try:
            a_arr, b_arr = np.asarray(a), np.asarray(b)
        except (ValueError, TypeError):
            a_arr = b_arr = None
        if a_arr is not None and a_arr.ndim == 2 and a_arr.shape[-1] == 3 and b_arr.size == 0:
            return Shape(a_arr, None, name=name or "(points, faces)")
        if (a_arr is not None and a_arr.ndim == 2 and b_arr.ndim == 2 and a_arr.shape[-1] == 3
                and (np.issubdtype(b_arr.dtype, np.integer) or len(a_arr) != 1)):
            return Shape(a_arr, b_arr, name=name or "(points, faces)")
    try:
        arr = np.asarray(obj)
    except (ValueError, TypeError) as e:
        raise GeometryError(f"as_shape: cannot interpret {type(obj).__name__} as geometry ({e})") from None
    if arr.dtype == object:
        raise GeometryError(f"as_shape: cannot interpret {type(obj).__name__} as geometry")
    return Shape(arr, faces, name=name or "points")


# ----------------------------------------------------------------------------------------------
# small geometric helpers (vectorised)
# ----------------------------------------------------------------------------------------------
def face_normals(points: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """(m, 3) face normals (right-hand rule); unnormalised ones have length 2 * area."""
    v = points[faces]
    n = _cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    if normalize:
        ln = _rownorm(n)[:, None]
        n = n / np.where(ln > 0, ln, 1.0)
    return n


def midpoint_subdivision(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle split in four at its edges' midpoints: (points, faces) with the input points first, in
    their order and unmoved (one new point per edge), and the triangles' orientation kept."""
    V = np.asarray(points, np.float64)
    F = np.asarray(faces, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or
                                                                                        F.max() >= len(V))):
        raise GeometryError(f"midpoint_subdivision: expected (n, 3) points and (m, 3) faces indexing them, got "
                            f"{V.shape} and {F.shape}")
    edges, inv = _unique_edges(F, len(V))
    ab, bc, ca = (len(V) + inv.reshape(3, -1))
    a, b, c = F.T
    F2 = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.vstack([V, 0.5 * (V[edges[:, 0]] + V[edges[:, 1]])]), F2


def _unique_edges(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(edges (e, 2), each lower vertex first, sorted; the edge of each face corner pair, (3 m,): the faces' edges
    01, then 12, then 20) of a triangle mesh of ``n`` vertices (one key per edge: ``np.unique`` over rows is ~40x
    slower)."""
    F = np.asarray(faces, np.int64)
    corners = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    key, inv = np.unique(corners[:, 0] * n + corners[:, 1], return_inverse=True)
    return np.stack([key // n, key % n], axis=1), inv.ravel()


def vertex_areas(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) barycentric lumped vertex areas (a third of each incident triangle's area)."""
    a = 0.5 * np.linalg.norm(face_normals(points, faces, normalize=False), axis=1)
    return np.bincount(faces.ravel(), weights=np.repeat(a / 3.0, 3), minlength=len(points))


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals; isolated vertices get (0, 0, 0)."""
    fn = face_normals(points, faces, normalize=False)
    idx = faces.ravel()
    w = np.repeat(fn, 3, axis=0)
    out = np.stack([np.bincount(idx, weights=w[:, j], minlength=len(points)) for j in range(3)], axis=1)
    ln = _rownorm(out)[:, None]
    return out / np.where(ln > 0, ln, 1.0)


def mesh_components(faces: np.ndarray, n: int) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh (vertices linked by face edges): (count, labels (n,))."""
    i = faces[:, [0, 1, 2]].ravel()
    j = faces[:, [1, 2, 0]].ravel()
    A = sp.coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n)).tocsr()
    return connected_components(A, directed=False)


def median_spacing(points: np.ndarray, k: int = 1, tree: cKDTree | None = None,
                   max_samples: int = 200_000) -> float:
    """Median distance of a point to its k-th nearest neighbour (on a deterministic subsample if large)."""
    n = len(points)
    if n < 2:
        return 0.0
    k = min(k, n - 1)
    tree = tree if tree is not None else cKDTree(points)
    q = points if n <= max_samples else points[np.linspace(0, n - 1, max_samples).astype(np.int64)]
    d, _ = tree.query(q, k=k + 1, workers=-1)
    return float(np.median(d[:, k]))


def point_cloud_components(points: np.ndarray, k: int = 10, radius_factor: float = 2.5,
                           knn: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[int, np.ndarray, float]:
    """Connected components of a point cloud: (count, labels (n,), radius).

    Graph: each point linked to its ``k`` nearest neighbours that lie within
    ``radius = radius_factor * median(distance to the k-th neighbour)``. ``knn`` = precomputed
    ``(distances, indices)`` of at least k neighbours, self excluded.
    """
    n = len(points)
    if n < 2:
        return n, np.zeros(n, np.int64), 0.0
    k = min(k, n - 1)
    if knn is None:
        knn = _knn(points, k)
    d, idx = knn[0][:, :k], knn[1][:, :k]
    radius = radius_factor * float(np.median(d[:, -1]))
    keep = d <= radius
    # (the graph made row by row as it is: no coordinate list sorted into rows, no second conversion inside)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(keep.sum(1), out=indptr[1:])
    A = sp.csr_matrix((np.ones(int(indptr[-1])), idx[keep], indptr), shape=(n, n))
    c, labels = connected_components(A, directed=False)
    return c, labels, radius


def _coherent_order(points: np.ndarray, cells: int = 200) -> np.ndarray:
    """A permutation that visits ``points`` voxel by voxel (row-major over a grid of ~``cells`` voxels along the
    diagonal): neighbouring queries then walk the same branches of a KD-tree."""
    lo, hi = _lo_hi(points)
    h = max(float(np.linalg.norm(hi - lo)) / cells, 1e-12)
    q = np.floor((points - lo) / h).astype(np.int64)
    dims = _lo_hi(q)[1] + 1
    return np.argsort((q[:, 1] * dims[0] + q[:, 0]) * dims[2] + q[:, 2], kind="stable")


_COHERENT_FROM = 150_000  # queries from which the coherent order pays (60k: 5-20% slower; 250k: 20-30% faster)


def _query_coherent(tree: cKDTree, queries: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``tree.query(queries, k, workers=-1)``, the same distances and indices, faster for many queries: they
    are answered in a spatially coherent order (a 1M-point cloud's 17 nearest neighbours: 7.6 -> 3.3 s on
    2 cores; a random order makes every query miss the cache)."""
    if len(queries) < _COHERENT_FROM:
        return tree.query(queries, k=k, workers=-1)
    o = _coherent_order(queries)
    return _unordered(tree.query(queries[o], k=k, workers=-1), o)


def _query_self(points: np.ndarray, k: int, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``cKDTree(points).query(points, k, workers=-1)`` (every point's k nearest, itself among them), the same
    distances and indices, answered in the tree's own leaf order: neighbouring queries walk the same branches, and
    the order costs no sort. ``tree``: one of ``points`` already made (default: a sliding-midpoint tree, whose
    queries are ~10% quicker; a 58k-point cloud's 17 nearest ~20% less than in the points' order)."""
    tree = tree if tree is not None else cKDTree(points, balanced_tree=False)
    o = tree.indices
    return _unordered(tree.query(tree.data[o], k=k, workers=-1), o)


def _unordered(answers: tuple, order: np.ndarray) -> tuple:
    """A kd-tree's (distances, indices) for questions asked in ``order``, put back in the questions' own order."""
    d, i = answers
    dd, ii = np.empty_like(d), np.empty_like(i)
    dd[order], ii[order] = d, i
    return dd, ii


def _knn(points: np.ndarray, k: int, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(distances, indices) (n, k) of the k nearest *other* points (``tree``: one of ``points``)."""
    k = min(k, len(points) - 1)
    d, i = _query_self(points, k + 1, tree)
    return d[:, 1:], i[:, 1:]


def estimate_point_normals(points: np.ndarray, neighbours: np.ndarray, chunk: int = 65536,
                           rows: np.ndarray | None = None) -> np.ndarray:
    """Unoriented PCA normals (n, 3): smallest-variance direction of each point's neighbourhood
    (``neighbours`` (n, k) indices; the point itself is included). ``rows``: only those points' normals (the
    same values as those rows of the whole)."""
    idx = np.arange(len(points)) if rows is None else np.asarray(rows, np.int64)
    n = len(idx)
    if n >= _NORMALS_SPLIT and (os.cpu_count() or 1) > 1:
        # two halves on two threads (the gathers, products and eigen-solves release the GIL): the same values,
        # ~1.9x faster
        from concurrent.futures import ThreadPoolExecutor

        h = (n + 1) // 2
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="o3dskin-normals") as pool:
            return np.vstack(list(pool.map(lambda r: _pca_normals(points, neighbours, r, chunk),
                                           (idx[:h], idx[h:]))))
    return _pca_normals(points, neighbours, idx, chunk)


_NORMALS_SPLIT = 20_000  # points from which PCA normals are computed on two threads


def _pca_normals(points: np.ndarray, neighbours: np.ndarray, idx: np.ndarray, chunk: int) -> np.ndarray:
    """:func:`estimate_point_normals` of the rows ``idx``, on this thread."""
    n = len(idx)
    out = np.empty((n, 3))
    for s in range(0, n, chunk):  # chunks bound the (chunk, k, 3) temporary
        r = idx[s:s + chunk]
        # offsets, the point's own is 0 (np.take: ~2x quicker than fancy indexing here, the same rows)
        rel = np.take(points, neighbours[r], 0) - np.take(points, r, 0)[:, None, :]
        m = rel.shape[1] + 1
        mu = rel.sum(1) / m
        x, y, z = rel[..., 0], rel[..., 1], rel[..., 2]
        cov = []
        for (u, v), (i, j) in zip(((x, x), (y, y), (z, z), (x, y), (x, z), (y, z)),
                                  ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            cov.append(np.einsum("ij,ij->i", u, v) - m * mu[:, i] * mu[:, j])
        out[s:s + chunk] = smallest_eigenvectors(*cov)
    return out


def smallest_eigenvectors(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, e: np.ndarray,
                          f: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (n, 3) of the smallest eigenvalue of the symmetric 3x3 matrices [[a, d, e], [d, b, f],
    [e, f, c]] (each argument (n,)), in closed form: the eigenvalue by the trigonometric solution of the
    characteristic cubic, the vector as the longest cross product of two rows of (matrix - eigenvalue I). The
    same directions as ``np.linalg.eigh``'s to rounding (~1e-8 rad; a repeated smallest eigenvalue: one vector of
    its plane) at ~5x less time; signs arbitrary (a normal's orientation is decided after)."""
    q = (a + b + c) / 3.0
    aq, bq, cq = a - q, b - q, c - q
    p = np.sqrt((aq * aq + bq * bq + cq * cq + 2.0 * (d * d + e * e + f * f)) / 6.0)
    ps = np.where(p > 0, p, 1.0)
    half_det = (aq * (bq * cq - f * f) - d * (d * cq - f * e) + e * (d * f - bq * e)) / (2.0 * ps ** 3)
    lam = q + 2.0 * p * np.cos(np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0 + 2.0 * np.pi / 3.0)
    r0 = np.stack([a - lam, d, e], 1)
    r1 = np.stack([d, b - lam, f], 1)
    r2 = np.stack([e, f, c - lam], 1)
    crosses = np.stack([_cross(r0, r1), _cross(r0, r2), _cross(r1, r2)])  # (3, n, 3)
    sq = np.einsum("knj,knj->kn", crosses, crosses)
    best = np.argmax(sq, axis=0)
    cols = np.arange(len(a))
    v, ln = crosses[best, cols], sq[best, cols]
    flat = ln <= 0  # (a multiple of the identity: every direction is an eigenvector)
    v[flat], ln[flat] = (0.0, 0.0, 1.0), 1.0
    return v / np.sqrt(ln)[:, None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (broadcasting), without np.cross's per-call overhead: the same values,
    each component written in place (stacking three component arrays cost ~6x more than computing them)."""
    a, b = np.asarray(a), np.asarray(b)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    np.multiply(a1, b2, out=out[..., 0])
    out[..., 0] -= a2 * b1
    np.multiply(a2, b0, out=out[..., 1])
    out[..., 1] -= a0 * b2
    np.multiply(a0, b1, out=out[..., 2])
    out[..., 2] -= a1 * b0
    return out


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.sum(a * b, 1)`` of two (n, 3) arrays: the same values (the three products summed in the same order),
    ~5x quicker (numpy reduces each row's three columns in a loop of its own)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _rownorm(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a, axis=1)`` of an (n, 3) array: the same values, ~5x quicker."""
    return np.sqrt(a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1] + a[:, 2] * a[:, 2])


def _lo_hi(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(X.min(0), X.max(0))`` of an (n, d) array, the same values ~10x quicker for many rows: numpy reduces a
    C-ordered array's few columns row by row; its transposed copy is reduced column by column."""
    X = np.asarray(X)
    if X.ndim != 2 or len(X) < 256:
        return X.min(0), X.max(0)
    T = np.ascontiguousarray(X.T)
    return T.min(1), T.max(1)


def units_hint(shape: Any) -> float:
    """Bounding-box height (extent along Y, the up axis) in the shape's units; ~1.5-2 for a human in metres."""
    s = as_shape(shape)
    if s.n_points == 0:
        return 0.0
    pts = s.points[np.all(np.isfinite(s.points), axis=1)]
    if len(pts) == 0:
        return 0.0
    return float(pts[:, 1].max() - pts[:, 1].min())


# ----------------------------------------------------------------------------------------------
# farthest point sampling
# ----------------------------------------------------------------------------------------------
_FPS_EXACT_BUDGET = 4e8  # n * k above which FPS runs on a voxel-grid pre-sample


def _fps_exact(P: np.ndarray, k: int, start: int) -> np.ndarray:
    x, y, z = (np.ascontiguousarray(P[:, j]) for j in range(3))
    n = len(P)
    idx = np.empty(k, np.int64)
    idx[0] = start
    d = np.full(n, np.inf)
    a = np.empty(n)
    b = np.empty(n)
    for i in range(1, k):  # O(k) python steps, each a vectorised O(n) update
        j = idx[i - 1]
        np.subtract(x, x[j], out=a)
        np.multiply(a, a, out=a)
        np.subtract(y, y[j], out=b)
        np.multiply(b, b, out=b)
        a += b
        np.subtract(z, z[j], out=b)
        np.multiply(b, b, out=b)
        a += b
        np.minimum(d, a, out=d)
        idx[i] = int(np.argmax(d))
    return idx


def _voxel_keys(P: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A voxel grid with ~>= ``target`` occupied voxels: (each point's voxel key, its integer cell, the grid's
    origin, the voxel size)."""
    lo, hi = _lo_hi(P)
    ext = np.maximum(hi - lo, 1e-12)
    # surfaces: occupied voxels ~ h^-2; start from the box size and refine with the power law
    h = float(np.sqrt((ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2]) * 2.0 / target))
    dims = None
    for _ in range(8):
        q = np.floor((P - lo) / h).astype(np.int64)
        dims = _lo_hi(q)[1] + 1
        keys = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        count = _n_distinct(keys, int(dims[0]) * int(dims[1]) * int(dims[2]))
        if target <= count <= 1.6 * target:
            break
        h *= float(np.sqrt(count / (1.25 * target))) if count > 0 else 0.5
    if count < target:  # never return fewer candidates than asked for: shrink until enough
        for _ in range(20):
            h *= 0.8
            q = np.floor((P - lo) / h).astype(np.int64)
            dims = _lo_hi(q)[1] + 1
            keys = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
            if _n_distinct(keys, int(dims[0]) * int(dims[1]) * int(dims[2])) >= target:
                break
    return keys, q, lo, h


def _n_distinct(keys: np.ndarray, size: int) -> int:
    """How many distinct values ``keys`` (in [0, size)) holds: a mark per possible value where that is cheaper
    than sorting (1M keys: ~10x faster), else np.unique."""
    if size <= 8 * len(keys) + 1_000_000:
        mark = np.zeros(size, bool)
        mark[keys] = True
        return int(np.count_nonzero(mark))
    return len(np.unique(keys))


def _voxel_representatives(P: np.ndarray, target: int) -> np.ndarray:
    """Indices of ~>= target points, one per occupied voxel (the point nearest the voxel centre)."""
    keys, q, lo, h = _voxel_keys(P, target)
    centre = lo + (q + 0.5) * h
    dist = np.einsum("ij,ij->i", P - centre, P - centre)
    # the points voxel by voxel (each voxel's in index order), then each voxel's first point at its least distance:
    # the same choice as sorting by (voxel, distance, index), at one sort of the keys alone
    order = np.argsort(keys, kind="stable")
    ks, ds = keys[order], dist[order]
    first = np.ones(len(ks), bool)
    first[1:] = ks[1:] != ks[:-1]
    group = np.cumsum(first) - 1
    hit = np.flatnonzero(ds == np.minimum.reduceat(ds, np.flatnonzero(first))[group])
    lead = np.ones(len(hit), bool)
    lead[1:] = group[hit[1:]] != group[hit[:-1]]
    return np.sort(order[hit[lead]])


def _voxel_centroids(P: np.ndarray, target: int) -> np.ndarray:
    """(m, 3) centroids of the points of each of ~>= target occupied voxels (a dense cloud's noise averaged
    out), in the order of their voxel keys."""
    keys = _voxel_keys(P, target)[0]
    _, inv, count = np.unique(keys, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    return np.stack([np.bincount(inv, weights=P[:, a], minlength=len(count)) for a in range(3)], 1) / count[:, None]


def farthest_point_sample(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Indices (k,) of a farthest-point sample of ``points``, deterministic for a given ``seed``.

    The first index is drawn from ``np.random.default_rng(seed)``; each next one is the point farthest
    from those already chosen. Exact O(n k) vectorised loop when ``n * k <= 4e8`` (about a second);
    beyond that FPS runs over a voxel-grid pre-sample of ``max(3 k, 4e8 / k)`` evenly spread candidates,
    which keeps the cost ~linear in n (1M points -> 12k samples in about 2 s) at the price of
    being approximate; for very large k (> ~15000) the voxel-grid sample itself is returned, trimmed to k
    at random. ``k >= n`` returns all indices in FPS order (or ``arange(n)`` if that is large).
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"farthest_point_sample: expected (n, 3) points, got shape {P.shape}")
    n = len(P)
    k = int(k)
    if k <= 0:
        raise ValueError(f"farthest_point_sample: k must be positive, got {k}")
    if n == 0:
        raise ValueError("farthest_point_sample: no points")
    if not np.all(np.isfinite(P)):
        raise ValueError("farthest_point_sample: points contain NaN or infinite values")
    rng = np.random.default_rng(seed)
    start = int(rng.integers(n))
    if k >= n:
        if n * n > _FPS_EXACT_BUDGET:
            return np.arange(n, dtype=np.int64)
        k = n
    if n * k <= _FPS_EXACT_BUDGET:
        return _fps_exact(P, k, start)
    n_cand = int(min(n, max(3 * k, _FPS_EXACT_BUDGET / k)))
    if n_cand * k > 2 * _FPS_EXACT_BUDGET:
        # very large k: a voxel-grid sample of ~k points, trimmed to k at random (still evenly spread)
        cand = _voxel_representatives(P, k)
        if len(cand) > k:
            cand = np.sort(rng.choice(cand, size=k, replace=False))
        return cand
    cand = np.arange(n, dtype=np.int64) if n_cand >= n else _voxel_representatives(P, n_cand)
    if len(cand) <= k:
        return cand[:k]
    C = P[cand]
    c_start = int(np.argmin(np.einsum("ij,ij->i", C - P[start], C - P[start])))
    return cand[_fps_exact(C, k, c_start)]


# ----------------------------------------------------------------------------------------------
# cleaning
# ----------------------------------------------------------------------------------------------
def _check_spread(points: np.ndarray, name: str) -> None:
    lo, hi = _lo_hi(points)
    diag = float(np.linalg.norm(hi - lo))
    if diag == 0.0:
        raise GeometryError(f"{name}: all {len(points)} points are identical (zero extent)")
    c = points - points.mean(0)
    cov = (c.T @ c) / len(points)
    ev = np.linalg.eigvalsh(cov)
    if ev[1] <= 1e-12 * ev[2]:
        raise GeometryError(f"{name}: all {len(points)} points are collinear (no surface)")


def _merge_duplicates(points: np.ndarray, tol: float, knn: tuple | None = None) -> np.ndarray:
    """Representative labels: rep[i] = smallest index of the duplicate cluster of point i. ``knn``: the
    points' (distances, indices) of their k nearest, themselves included; enough unless some point has all k
    within ``tol``."""
    n = len(points)
    if tol > 0:
        if knn is not None and not np.any(knn[0][:, -1] <= tol):
            close = knn[0] <= tol
            pairs = np.stack([np.repeat(np.arange(n), close.sum(1)), knn[1][close]], 1)
            pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        else:
            pairs = cKDTree(points).query_pairs(tol, output_type="ndarray")
    else:
        _, inv = np.unique(points, axis=0, return_inverse=True)
        inv = inv.ravel()
        first = np.full(inv.max() + 1, n, np.int64)
        np.minimum.at(first, inv, np.arange(n))
        return first[inv]
    if len(pairs) == 0:
        return np.arange(n, dtype=np.int64)
    A = sp.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
    _, lab = connected_components(A, directed=False)
    first = np.full(lab.max() + 1, n, np.int64)
    np.minimum.at(first, lab, np.arange(n))
    return first[lab]


def _near_groups(points: np.ndarray, labels: np.ndarray, ncomp: int, tol: float) -> np.ndarray:
    """Group connected components whose points come within ~tol of each other: (ncomp,) group labels.

    Vectorised voxel test: components sharing a voxel of side ``tol`` or two 26-adjacent voxels are linked
    (so the grouping distance is between tol and ~3.5 tol).
    """
    if ncomp <= 1 or len(points) == 0 or tol <= 0:
        return np.zeros(max(ncomp, 1), np.int64)
    q = np.floor((points - _lo_hi(points)[0]) / tol).astype(np.int64) + 1
    dims = _lo_hi(q)[1] + 2
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    lab = labels.astype(np.int64)
    if int(dims[0]) * int(dims[1]) * int(dims[2]) < (1 << 62) // max(ncomp, 1):  # (Python integers: no overflow)
        # (voxel, label) entries: one int64 per pair, unique in 1-D (~10x faster than rows of two at 1M points;
        # the same sorted entries)
        u = np.unique(key * ncomp + lab)
        kl = np.stack([u // ncomp, u % ncomp], 1)
    else:
        kl = np.unique(np.stack([key, lab], 1), axis=0)
    ukey, start, cnt = np.unique(kl[:, 0], return_index=True, return_counts=True)
    src_all, dst_all = [], []
    g = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    for off in g:  # 27 voxel offsets, vectorised over the occupied voxels
        nk = kl[:, 0] + (off[0] * dims[1] + off[1]) * dims[2] + off[2]
        pos = np.clip(np.searchsorted(ukey, nk), 0, len(ukey) - 1)
        hit = np.flatnonzero(ukey[pos] == nk)
        c = cnt[pos[hit]]
        src = np.repeat(hit, c)
        within = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        dst = np.repeat(start[pos[hit]], c) + within
        src_all.append(kl[src, 1])
        dst_all.append(kl[dst, 1])
    a, b = np.concatenate(src_all), np.concatenate(dst_all)
    A = sp.coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(ncomp, ncomp)).tocsr()
    return connected_components(A, directed=False)[1]


def _directions26() -> np.ndarray:
    g = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    g = g[np.any(g != 0, axis=1)].astype(np.float64)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def orient_normals(points: np.ndarray, normals: np.ndarray, neighbours: np.ndarray, *,
                   off_plane: float = 1.0, evidence: np.ndarray | None = None) -> np.ndarray:
    """Consistently oriented, outward copy of unoriented ``normals`` (n, 3) of ``points`` (n, 3).

    Hoppe's minimum spanning tree over the ``neighbours`` graph ((n, k) indices; entries equal to the row's own
    index are ignored), an edge costing ``1 - |n_i . n_j|`` (tangent planes alike) plus ``off_plane`` times the
    mean ``|n . e|`` of its direction ``e`` along the two normals: an edge across a gap (an arm against the torso,
    the inner thighs) leaves the tangent planes and costs more, so the orientation rarely crosses between two
    facing surfaces. Each point's sign is the product of the signs along its tree path (pointer jumping,
    vectorised). Each connected part of the graph is turned outward by its own vote (:func:`_outward_vote`);
    parts under ``max(100, 1%)`` of the points follow their nearest point of the larger parts.

    ``evidence`` (n,): per point +1 where its normal (as given) is known to point outward, -1 inward, 0 unknown
    (:func:`outside_evidence`). Where more than _TREE_CONFIRMED of it contradicts the tree, the signs come from
    it instead: the signs s minimising sum over edges w_ij (s_i - sigma_ij s_j)^2 + sum over points
    c_i (s_i - e_i)^2 (sigma_ij the sign of n_i . n_j, w_ij = exp(-(cost / 0.3)^2) of the edge cost above; e_i
    the evidence at c_i = 1, elsewhere the tree's sign at c_i = _TREE_PRIOR: a signed graph Laplacian, solved by
    conjugate gradients), so that no single tree edge across a gap flips a whole region — the tree's failure on
    real characters' clouds (a clothed body's normals 83% inward: 26% with evidence; a jointed mannequin's 35%:
    23%). Evidence that confirms the tree (the generated scans), or none: the tree and its vote."""
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    nb = np.asarray(neighbours)
    n = len(P)
    if P.ndim != 2 or P.shape[1] != 3 or n == 0:
        raise GeometryError(f"orient_normals: points must be a non-empty (n, 3) array, got shape {P.shape}")
    if N.shape != P.shape:
        raise GeometryError(f"orient_normals: normals must have the points' shape {P.shape}, got {N.shape}")
    if nb.ndim != 2 or len(nb) != n or not np.issubdtype(nb.dtype, np.integer) or nb.size == 0 \
            or nb.min() < 0 or nb.max() >= n:
        raise GeometryError(f"orient_normals: neighbours must be an (n={n}, k) integer array of point indices, "
                            f"got shape {nb.shape}, dtype {nb.dtype}")
    nb = nb.astype(np.int64, copy=False)
    i = np.repeat(np.arange(n), nb.shape[1])
    j = nb.ravel()
    ok = i != j
    i, j = i[ok], j[ok]
    e = np.take(P, j, 0) - np.take(P, i, 0)  # (np.take: ~3x quicker than fancy indexing for three columns)
    e /= np.maximum(_rownorm(e), 1e-300)[:, None]
    ni, nj = np.take(N, i, 0), np.take(N, j, 0)
    w = (1.0 - np.abs(np.einsum("ij,ij->i", ni, nj))
         + 0.5 * off_plane * (np.abs(np.einsum("ij,ij->i", ni, e)) + np.abs(np.einsum("ij,ij->i", nj, e))))
    if evidence is not None:
        ev = np.asarray(evidence, np.float64).ravel()
        if ev.shape != (n,):
            raise GeometryError(f"orient_normals: evidence must have one value per point ({n}), got {ev.shape}")
        ev = np.sign(ev)
    tree_n = _tree_orientation(P, N, i, j, w)
    if evidence is None or not np.any(ev):
        return tree_n
    tree = np.sign(np.einsum("ij,ij->i", tree_n, N))
    if np.mean(tree[ev != 0] != ev[ev != 0]) < _TREE_CONFIRMED:
        return tree_n  # (the evidence confirms the tree: the generated scans)
    # the tree's answer is a weak prior everywhere (where the evidence is sparse it decides)
    weight = np.where(ev != 0, 1.0, _TREE_PRIOR)
    sg = _evidence_signs(i, j, w, np.sign(np.einsum("ij,ij->i", ni, nj)), np.where(ev != 0, ev, tree), weight)
    return N * sg[:, None]


def _tree_orientation(P: np.ndarray, N: np.ndarray, i: np.ndarray, j: np.ndarray, w: np.ndarray) -> np.ndarray:
    """:func:`orient_normals`' spanning tree over the edges (i, j) of cost ``w``, and each part's vote."""
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

    n = len(P)
    # (the graph is read as undirected: an edge listed both ways counts once)
    T = minimum_spanning_tree(sp.csr_matrix((w + 1e-9, (i, j)), shape=(n, n)))
    ncomp, lab = connected_components(T, directed=False)
    # one traversal of the whole forest: a virtual node joined to the first point of every part
    first = np.full(ncomp, -1, np.int64)
    first[lab[::-1]] = np.arange(n)[::-1]
    Tc = T.tocoo()
    r = np.concatenate([Tc.row, first])
    c = np.concatenate([Tc.col, np.full(ncomp, n)])
    F = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(n + 1, n + 1))
    _, pred = breadth_first_order(F, n, directed=False, return_predecessors=True)
    ptr = pred[:n].astype(np.int64)
    ptr[first] = first
    sg = np.sign(np.einsum("ij,ij->i", N, N[ptr]))
    sg[sg == 0] = 1.0
    for _ in range(64):  # pointer jumping: sg[v] = product of the signs from v up to ptr[v]
        if np.all(ptr[ptr] == ptr):
            break
        sg = sg * sg[ptr]
        ptr = ptr[ptr]
    sg = sg * sg[ptr]  # (a part's first point has sign +1)
    out = N * sg[:, None]
    # each large part outward by its own vote, the small ones after their nearest larger-part point
    size = np.bincount(lab, minlength=ncomp)
    big = size >= max(100, 0.01 * n)
    if not np.any(big):
        big = size == size.max()
    flip = np.ones(ncomp)
    for q in np.flatnonzero(big):
        m = lab == q
        flip[q] = 1.0 if _outward_vote(P[m], out[m]) >= 0 else -1.0
    out *= flip[lab][:, None]
    small = ~big[lab]
    if np.any(small):
        bi = np.flatnonzero(~small)
        _, near = cKDTree(P[bi]).query(P[small], workers=-1)
        agree = np.sign(np.einsum("ij,ij->i", out[small], out[bi[near]]))
        vote = np.bincount(lab[small], weights=agree, minlength=ncomp)
        out[small] *= np.where(vote[lab[small]] < 0, -1.0, 1.0)[:, None]
    return out


_EVIDENCE_SCALE = 0.3  # edge cost (tangent planes apart + off-plane) at which an edge's weight falls to 1/e
_TREE_PRIOR = 0.005  # weight of the tree's own sign per point (evidence: 1 per point)
_TREE_CONFIRMED = 0.01  # share of the evidence against the tree below which the tree stands as it is


def _evidence_signs(i: np.ndarray, j: np.ndarray, cost: np.ndarray, sigma: np.ndarray, e: np.ndarray,
                    weight: np.ndarray) -> np.ndarray:
    """:func:`orient_normals`' evidence solve on the edges (i, j) (their ``cost``, ``sigma`` = the sign of
    n_i . n_j): each point's sign, given the signs ``e`` asked for with ``weight``."""
    from scipy.sparse.linalg import cg

    n = len(e)
    w = np.exp(-(cost / _EVIDENCE_SCALE) ** 2)
    # (each listed edge counts once each way: a pair listed both ways counts twice, as in the tree's costs)
    r, c = np.concatenate([i, j]), np.concatenate([j, i])
    W = sp.csr_matrix((0.5 * np.concatenate([w * sigma, w * sigma]), (r, c)), shape=(n, n))
    deg = 0.5 * np.bincount(r, weights=np.concatenate([w, w]), minlength=n)
    diag = deg + weight
    A = (sp.diags(diag) - W).tocsr()
    x, _ = cg(A, weight * e, rtol=1e-3, maxiter=max(1000, n // 10), M=sp.diags(1.0 / diag))
    return np.where(x >= 0, 1.0, -1.0)


_PROBE_VOXEL = 1.5  # evidence voxels: x the median distance to the 8th nearest point (a closed sampled surface)
_PROBE_STEPS = 2.5  # ... and how many of them along the normal each way the inside / outside is read
_PROBE_GRID = 150_000  # voxels in the cloud's box at most


def outside_evidence(points: np.ndarray, normals: np.ndarray, cloud: np.ndarray | None = None,
                     voxel: float | None = None) -> np.ndarray:
    """Per point of ``points`` (n, 3) with unoriented ``normals`` (n, 3): +1 where its normal points out of the
    shape ``cloud`` (default: the points themselves) samples, -1 where it points in, 0 where that cannot be
    told.

    The cloud's voxels (size ``voxel``, default 1.5 x the median distance to the 8th nearest point: the sampled
    surface closed; at most _PROBE_GRID voxels in its box) are dilated by one; the free voxels connected to the
    grid's border are the outside, the other free voxels the enclosed inside. A point's evidence is read 2.5
    voxels along its normal both ways: outside on one side and enclosed on the other. Where holes let the
    outside in (a scan's), the inward probe meets the surface again (a thin part, a limb) or lands in another
    part's voxels (an arm against the torso), nothing is told: on generated scans with holes 2-34% of the points
    get evidence, on real characters' closed clouds 11-28%, on a closed shell 73%; with true normals at most
    0.01% of it was wrong."""
    Q = np.asarray(points, np.float64)
    Nq = np.asarray(normals, np.float64)
    X = Q if cloud is None else np.asarray(cloud, np.float64)
    if Q.ndim != 2 or Q.shape[1] != 3 or Nq.shape != Q.shape or X.ndim != 2 or X.shape[1] != 3 or len(X) < 9:
        raise GeometryError(f"outside_evidence: expected (n, 3) points and normals and a cloud of >= 9 points, got "
                            f"{Q.shape}, {Nq.shape}, {X.shape}")
    if voxel is None:
        voxel = _evidence_voxel(X)
    x_lo, x_hi = _lo_hi(X)
    ext = x_hi - x_lo
    # (at most ~_PROBE_GRID voxels in the box: a finer grid costs more than it tells)
    h = max(float(voxel), float(np.prod(ext + 1e-12) / _PROBE_GRID) ** (1.0 / 3.0))
    if not np.isfinite(h) or h <= 0:
        return np.zeros(len(Q))
    pad = int(np.ceil(_PROBE_STEPS)) + 3
    lo = x_lo - pad * h
    dims = np.floor((x_hi - lo) / h).astype(np.int64) + pad + 1
    occ = np.zeros(dims, bool)
    cell = np.floor((X - lo) / h).astype(np.int64)
    occ[cell[:, 0], cell[:, 1], cell[:, 2]] = True
    grown = occ.copy()  # dilated by one voxel (26 neighbours): small gaps between samples closed
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                src = occ[max(dx, 0):dims[0] + min(dx, 0), max(dy, 0):dims[1] + min(dy, 0),
                          max(dz, 0):dims[2] + min(dz, 0)]
                grown[max(-dx, 0):dims[0] + min(-dx, 0), max(-dy, 0):dims[1] + min(-dy, 0),
                      max(-dz, 0):dims[2] + min(-dz, 0)] |= src
    outside = _outside_of(~grown)
    enclosed = ~grown & ~outside  # free space the outside does not reach: a closed body's inside

    def state(Y):  # 1 outside, -1 enclosed, 0 in the sampled surface's voxels
        c = np.clip(np.floor((Y - lo) / h).astype(np.int64), 0, dims - 1)
        return outside[c[:, 0], c[:, 1], c[:, 2]].astype(np.int8) - enclosed[c[:, 0], c[:, 1], c[:, 2]]

    # outside on one side, inside on the other: where holes let the outside in (a scan's), or the inward probe
    # meets the surface again (a thin part), nothing is told
    fwd, back = state(Q + _PROBE_STEPS * h * Nq), state(Q - _PROBE_STEPS * h * Nq)
    return np.where((fwd == 1) & (back == -1), 1.0, np.where((back == 1) & (fwd == -1), -1.0, 0.0))


def _evidence_voxel(points: np.ndarray, neighbours: np.ndarray | None = None) -> float:
    """:func:`outside_evidence`'s default voxel: _PROBE_VOXEL x the median distance to the 8th nearest point
    (:func:`median_spacing`), or from the cloud's sorted nearest ``neighbours`` ((n, k >= 8), self excluded) on 20k
    of its points."""
    if neighbours is None:
        return _PROBE_VOXEL * median_spacing(points, k=8)
    rows = np.arange(len(points)) if len(points) <= 20_000 else \
        np.random.default_rng(0).choice(len(points), 20_000, replace=False)
    d8 = _rownorm(points[neighbours[rows, min(7, neighbours.shape[1] - 1)]] - points[rows])
    return _PROBE_VOXEL * float(np.median(d8))


def _outside_of(free: np.ndarray) -> np.ndarray:
    """The free voxels of a 3D grid connected to its border through free voxels sharing a face: the connected
    components of the grid's runs of free voxels along its last axis (runs side by side along the other two
    axes are joined), those with a voxel on the border. (Four times faster than flood-fill sweeps, the same
    voxels.)"""
    shape = free.shape
    starts = free.copy()
    starts[:, :, 1:] &= ~free[:, :, :-1]
    run = np.cumsum(starts.ravel(), dtype=np.int64).reshape(shape) - 1  # (at a free voxel: its run's number)
    n = int(np.count_nonzero(starts))
    if n == 0:
        return np.zeros(shape, bool)
    side0 = free[:-1] & free[1:]
    side1 = free[:, :-1] & free[:, 1:]
    a = np.concatenate([run[:-1][side0], run[:, :-1][side1]])
    b = np.concatenate([run[1:][side0], run[:, 1:][side1]])
    # (the coordinate list as it is: connected_components makes its own compressed copy, once)
    n_parts, part = connected_components(sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    outside = np.zeros(n_parts, bool)
    for ax in range(3):  # the parts with a voxel on the border
        for end in (0, -1):
            outside[part[np.take(run, end, axis=ax)[np.take(free, end, axis=ax)]]] = True
    out = np.zeros(shape, bool)
    out[free] = outside[part[run[free]]]
    return out


def _outward_vote(points: np.ndarray, normals: np.ndarray) -> float:
    """In [-1, 1]: > 0 when normals point outward. At the extreme points of the shape along 26 directions
    the outward normal must have a positive component along the direction."""
    n = len(points)
    m = max(3, min(200, n // 500))
    votes = []
    for d in _directions26():  # 26 fixed directions, vectorised over the points
        s = points @ d
        top = np.argpartition(-s, min(m, n - 1))[:m]
        votes.append(np.sign(normals[top] @ d))
    return float(np.mean(np.concatenate(votes)))


def _orient_mesh(points: np.ndarray, faces: np.ndarray, labels: np.ndarray, report: dict) -> np.ndarray:
    """Consistent, outward face orientation (per connected component)."""
    if len(faces) == 0:
        return faces
    faces = faces.copy()
    # consistency: a consistently oriented manifold mesh uses every directed edge at most once
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = len(points)
    ekey = e[:, 0] * n + e[:, 1]
    _, cnt = np.unique(ekey, return_counts=True)
    if np.any(cnt > 1):
        from ._lazy import open3d
        o3d = open3d()
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(points),
                                      o3d.utility.Vector3iVector(faces.astype(np.int32)))
        ok = False
        with _quiet_o3d():
            if m.is_edge_manifold(allow_boundary_edges=True):
                ok = bool(m.orient_triangles())
        if ok:
            new = np.asarray(m.triangles).astype(np.int64)
            report["faces_reoriented_consistently"] = int(np.sum(np.any(new != faces, axis=1)))
            faces = new
        else:
            report["inconsistent_orientation"] = "mesh is not orientable / not edge-manifold; left as is"
    # global: signed volume per component (relative to the component centroid, so it is also a
    # distance-weighted majority vote for open meshes)
    flab = labels[faces[:, 0]]
    ncomp = int(labels.max()) + 1
    cnt_v = np.bincount(labels, minlength=ncomp).astype(np.float64)
    cen = np.stack([np.bincount(labels, weights=points[:, j], minlength=ncomp) for j in range(3)], 1)
    cen /= np.maximum(cnt_v, 1)[:, None]
    v = points[faces] - cen[flab][:, None, :]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) / 6.0
    cvol = np.bincount(flab, weights=vol, minlength=ncomp)
    flip_comp = cvol < 0
    if np.any(flip_comp):
        fl = flip_comp[flab]
        faces[fl] = faces[fl][:, [0, 2, 1]]
        report["components_flipped_outward"] = int(flip_comp.sum())
    return faces


_ORIENT_K = 10  # neighbours per point in the orientation graph
_NORMAL_K = 16  # neighbours (besides the point) of a tangent plane's PCA
_DENSE_NORMALS = 120_000  # clouds with more points get their normals from voxel centroids
_EVIDENCE_ENOUGH = 0.02  # share of points with outside evidence from which the extreme points' vote is not asked


def _point_cloud_normals(points: np.ndarray, given: np.ndarray | None, estimate: bool | None,
                         report: dict, neighbours: np.ndarray, orient_max: int = 12_000,
                         dense_max: int = _DENSE_NORMALS, orientation: str = "outside") -> np.ndarray:
    n = len(points)
    use_given = False
    if given is not None and estimate is not True:
        ln = np.linalg.norm(given, axis=1)
        use_given = bool(np.all(np.isfinite(given)) and np.all(ln > 1e-12))
    if use_given:
        normals = given / np.linalg.norm(given, axis=1, keepdims=True)
        report["normals"] = "from input"
    else:
        if estimate is False:
            raise GeometryError("normals missing or invalid and estimate_normals=False")
        if n > dense_max:
            # a dense cloud's nearest points span a few millimetres, where the scanner's noise decides the
            # tangent plane: the normals are estimated on the centroids of about dense_max / 2 voxels (the
            # spacing of a 60k-point body; each centroid averages the noise of the voxel's points) and every point
            # takes its nearest centroid's
            R = _voxel_centroids(points, dense_max // 2)
            nr = _point_cloud_normals(R, None, True, report, _knn(R, _NORMAL_K)[1], orient_max, dense_max,
                                      orientation)
            report["normals"] = (f"estimated on the centroids of {len(R)} voxels (PCA of {_NORMAL_K + 1} "
                                 f"nearest), each point its nearest centroid's")
            return nr[_query_coherent(cKDTree(R), points, 1)[1]]
        if neighbours.shape[1] < min(_NORMAL_K, n - 1):  # (a dense input thinned below dense_max by the cleaning)
            neighbours = _knn(points, _NORMAL_K)[1]
        report["normals"] = f"estimated (PCA of {neighbours.shape[1] + 1} nearest points)"
        # consistent orientation (Hoppe's minimum spanning tree, :func:`orient_normals`), on a voxel-grid
        # subsample for large clouds; every point then follows a nearby sample point
        # which way is out, where the cloud says so (:func:`outside_evidence`), decides the orientation of each
        # part it reaches; the tree (and a vote of extreme points) only where it says nothing
        normals = estimate_point_normals(points, neighbours)
        if n <= orient_max:
            ev = outside_evidence(points, normals, voxel=_evidence_voxel(points, neighbours)) \
                if orientation == "outside" else None
            normals = orient_normals(points, normals, neighbours[:, :_ORIENT_K], evidence=ev)
        else:
            from concurrent.futures import ThreadPoolExecutor

            sub = _voxel_representatives(points, orient_max)
            Q = points[sub]
            tq = cKDTree(Q)

            def follow(Nq):
                """Each point's sub-sample neighbour (of 4) whose tangent plane it lies closest to (it follows its
                orientation: not copied from the opposite side of thin parts)."""
                nb = tq.query(points, k=4, workers=1)[1]
                off = np.abs(np.einsum("ikj,ikj->ik", points[:, None, :] - Q[nb], Nq[nb]))
                return nb[np.arange(n), np.argmin(off, axis=1)]

            # (a plane's distance does not depend on its normal's sign: found on another thread while the sample's
            # normals are oriented, the same neighbours as after)
            with ThreadPoolExecutor(max_workers=1, thread_name_prefix="o3dskin-orient") as pool:
                nearest = pool.submit(follow, normals[sub])
                ev = outside_evidence(Q, normals[sub], points, voxel=_evidence_voxel(points, neighbours)) \
                    if orientation == "outside" else None
                sn = orient_normals(Q, normals[sub], _knn(Q, _ORIENT_K, tree=tq)[1], evidence=ev)
                best = nearest.result()
            sg = np.sign(np.einsum("ij,ij->i", normals, sn[best]))
            sg[sg == 0] = 1.0
            normals *= sg[:, None]
    vs = np.arange(n) if n <= 200_000 else np.linspace(0, n - 1, 200_000).astype(np.int64)
    vote = _outward_vote(points[vs], normals[vs])
    evidenced = 0.0
    if not use_given:
        evidenced = 0.0 if ev is None else float(np.mean(ev != 0))
        report["outside_evidence"] = round(evidenced, 4)  # (the share of points it decided)
    if vote < 0 and evidenced < _EVIDENCE_ENOUGH:  # (with enough evidence the outside said which way is out)
        normals, vote = -normals, -vote
        report["normals_flipped_outward"] = True
    report["outward_vote"] = round(vote, 4)
    return normals


def _outside_parts(W: np.ndarray, F: np.ndarray, lab: np.ndarray, big: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """The ``parts`` (component labels of faces' vertices) whose vertices lie mostly outside the surface made of
    the ``big`` components (Open3D ray-casting occupancy; an open surface counts what its rays say)."""
    from ._lazy import open3d
    o3d = open3d()
    fl = lab[F[:, 0]]
    Fb = F[big[fl]]
    if len(Fb) == 0:
        return np.zeros(0, np.int64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(W.astype(np.float32)), o3d.core.Tensor(Fb.astype(np.uint32)))
    cand = np.flatnonzero(np.isin(lab, parts) & (np.bincount(F.ravel(), minlength=len(W)) > 0))
    if len(cand) == 0:
        return np.zeros(0, np.int64)
    occ = scene.compute_occupancy(o3d.core.Tensor(W[cand].astype(np.float32))).numpy() > 0.5
    inside = np.bincount(lab[cand], weights=occ.astype(float), minlength=int(lab.max()) + 1)
    count = np.bincount(lab[cand], minlength=int(lab.max()) + 1)
    frac = inside[parts] / np.maximum(count[parts], 1)
    return parts[frac < 0.5]


def clean(shape: Any, *, keep: str = "largest", min_points: int = 100, merge_tol: float | None = None,
          scale: float | None = None, check_units: bool = True, island_ratio: float = 0.3,
          attach_ratio: float = 0.03, min_part: float = 0.01, nonfinite: str = "raise",
          estimate_normals: bool | None = None, orientation: str = "outside") -> Shape:
    """Validate and repair geometry; returns a new :class:`Shape` (see the module docstring).

    Parameters
    ----------
    shape : anything :func:`as_shape` accepts.
    keep : ``'largest'`` keeps the main body. Connected components (meshes: face connectivity, sized by
        area; point clouds: radius graph, sized by point count) closer to each other than about
        ``attach_ratio`` x the bounding-box diagonal form one body (modular characters, clothes, a separate
        head, holes in a scan). The largest body is kept, minus its parts smaller than ``min_part`` of it that
        lie inside it (eyes, teeth; small parts outside — a mannequin's finger segments — are kept); other
        bodies are dropped as islands and reported — unless one is at least
        ``island_ratio`` as large, which raises ``GeometryError("... two separate bodies? ...")``.
        ``'all'`` keeps everything. Dropped points map to their nearest kept point in ``inverse_map``.
    min_points : fewer points (before or after cleaning) raise.
    merge_tol : duplicate-vertex merge distance relative to the bounding-box diagonal (default 1e-6;
        0 merges exact duplicates only).
    scale : multiply coordinates by this first (e.g. 0.001 for millimetres). Output is in metres: with
        ``check_units`` a largest bounding-box side above 10 is refused ("looks like millimetres or
        centimetres").
    nonfinite : ``'raise'`` (default) or ``'drop'`` points with NaN / inf coordinates.
    estimate_normals : None = estimate point-cloud normals only when missing or invalid; True = always.
    orientation : how estimated point-cloud normals are turned outward: ``'outside'`` (default) where the cloud
        itself says which way is out (:func:`outside_evidence`), a spanning tree of the tangent planes where it
        says nothing; ``'tree'`` the tree and a vote of the extreme points alone (:func:`orient_normals`).
        Mesh normals always come from the (re-oriented) faces.
    """
    s = as_shape(shape)
    name = s.name
    if keep not in ("largest", "all"):
        raise ValueError(f"clean: keep must be 'largest' or 'all', got {keep!r}")
    if nonfinite not in ("raise", "drop"):
        raise ValueError(f"clean: nonfinite must be 'raise' or 'drop', got {nonfinite!r}")
    if orientation not in ("outside", "tree"):
        raise ValueError(f"clean: orientation must be 'outside' or 'tree', got {orientation!r}")
    report: dict = {k: v for k, v in s.report.items() if k == "source"}
    pts = s.points
    faces = s.faces
    was_mesh = s.is_mesh
    n0 = len(pts)
    report["n_input"] = n0
    if n0 == 0:
        raise GeometryError(f"{name}: empty geometry (no points)")

    # the working set is described by `orig` (index into s.points of each current point)
    orig = np.arange(n0, dtype=np.int64)
    finite = np.all(np.isfinite(pts), axis=1)
    if not np.all(finite):
        nb = int(np.sum(~finite))
        if nonfinite == "raise":
            raise GeometryError(f"{name}: {nb} of {n0} points have NaN or infinite coordinates (first at index "
                                f"{int(np.argmax(~finite))}); fix the input or pass nonfinite='drop'")
        report["nonfinite_dropped"] = nb
        orig = orig[finite]
        if was_mesh:
            faces = faces[np.all(finite[faces], axis=1)]
    if len(orig) < min_points:
        raise GeometryError(f"{name}: only {len(orig)} valid points, at least min_points={min_points} needed")
    P = pts[orig]
    _check_spread(P, name)
    if scale is not None:
        scale = float(scale)
        if not np.isfinite(scale) or scale <= 0:
            raise GeometryError(f"{name}: scale must be a positive number, got {scale}")
        P = P * scale
        report["scale"] = scale

    # -- duplicate vertices ----------------------------------------------------------------------
    lo, hi = _lo_hi(P)
    diag = float(np.linalg.norm(hi - lo))
    rel = 1e-6 if merge_tol is None else float(merge_tol)
    if rel < 0:
        raise ValueError(f"clean: merge_tol must be >= 0, got {merge_tol}")
    # a point cloud's neighbours (itself and 16 more) serve the merge and, when nothing merges, the components
    # and the tangent planes; a dense cloud's tangent planes come from voxel centroids: 10 more are enough (1M
    # points: ~1.3 s less)
    kq = _NORMAL_K + 1 if len(P) <= _DENSE_NORMALS else 11
    knn_all = _query_self(P, kq) if not was_mesh and len(P) > kq else None
    rep = _merge_duplicates(P, rel * diag, knn_all)
    # `pos` maps every current point to its slot in the working arrays
    uniq = np.flatnonzero(rep == np.arange(len(P)))
    slot = np.full(len(P), -1, np.int64)
    slot[uniq] = np.arange(len(uniq))
    pos = slot[rep]  # (len(P),) working slot of each (finite) point
    if len(uniq) < len(P):
        report["duplicates_merged"] = int(len(P) - len(uniq))
    W = P[uniq]
    Worig = orig[uniq]

    # -- faces: remap, drop degenerate / duplicate, unreferenced vertices -----------------------------
    if was_mesh:
        # faces index s.points; translate to the working slots
        full_to_pos = np.full(n0, -1, np.int64)
        full_to_pos[orig] = pos
        F = full_to_pos[faces]
        degen = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
        if np.any(~degen):
            cr = np.linalg.norm(face_normals(W, F[~degen], normalize=False), axis=1)
            zero = np.zeros(len(F), bool)
            zero[np.flatnonzero(~degen)[cr <= 1e-12 * diag * diag]] = True
            degen |= zero
        if np.any(degen):
            report["degenerate_faces_dropped"] = int(degen.sum())
        F = F[~degen]
        if len(F):
            _, first = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
            if len(first) < len(F):
                report["duplicate_faces_dropped"] = int(len(F) - len(first))
                F = F[np.sort(first)]
        if len(F) == 0:
            raise GeometryError(f"{name}: the mesh has no valid (non-degenerate) triangles")
        used = np.bincount(F.ravel(), minlength=len(W)) > 0
        if not np.all(used):
            report["unreferenced_vertices_dropped"] = int((~used).sum())
    else:
        F = np.zeros((0, 3), np.int64)
        used = np.ones(len(W), bool)

    # -- connected components -----------------------------------------------------------------
    if was_mesh:
        ncomp, lab = mesh_components(F, len(W))
        size = np.bincount(lab, weights=vertex_areas(W, F), minlength=ncomp)
        size[np.bincount(lab[used], minlength=ncomp) == 0] = 0.0  # unreferenced singletons
        unit = "area"
    else:
        # 10 for the components, 16 for the tangent planes
        knn = (knn_all[0][:, 1:], knn_all[1][:, 1:]) if knn_all is not None and len(W) == len(P) else \
            _knn(W, _NORMAL_K)
        ncomp, lab, radius = point_cloud_components(W, knn=knn)
        report["component_radius"] = radius
        size = np.bincount(lab, minlength=ncomp).astype(np.float64)
        unit = "points"
    # parts closer than ~attach_ratio x the diagonal belong to the same body (modular characters, clothes,
    # a separate head, scan holes); bodies are groups of such parts
    group = _near_groups(W[used], lab[used], ncomp, attach_ratio * diag)
    gsize = np.bincount(group, weights=size, minlength=int(group.max()) + 1)
    main_g = int(np.argmax(gsize))
    keep_comp = np.zeros(ncomp, bool)
    if keep == "all":
        keep_comp[size > 0] = True
    else:
        others = np.flatnonzero(gsize >= island_ratio * gsize[main_g])
        others = others[others != main_g]
        if len(others):
            g2 = int(others[np.argmax(gsize[others])])
            mpts = W[used & (group[lab] == main_g)]
            opts = W[used & (group[lab] == g2)]
            gap = float(cKDTree(mpts).query(opts, k=1, workers=-1)[0].min())
            raise GeometryError(
                f"{name}: two separate bodies? a second part of {len(opts)} points "
                f"({100 * gsize[g2] / gsize[main_g]:.0f}% of the largest by {unit}) lies {gap:.3g} away from it "
                f"(overall diagonal {diag:.3g}); pass keep='all' to keep every part, or split the input")
        in_main = group == main_g
        keep_comp = in_main & (size > 0) & (size >= min_part * gsize[main_g])
        keep_comp[int(np.argmax(np.where(in_main, size, -1.0)))] = True
        small = in_main & (size > 0) & ~keep_comp
        if was_mesh and small.any():
            # a small part is dropped when it lies inside the body (eyes, teeth, a tongue), kept when it is
            # outside (the fingers and hands of a jointed mannequin, buttons, a separate ear)
            outside = _outside_parts(W, F, lab, keep_comp, np.flatnonzero(small))
            keep_comp[outside] = True
            small[outside] = False
            if len(outside):
                report["small_outer_parts_kept"] = int(len(outside))
        if small.any():
            report["small_parts_dropped"] = int(small.sum())
        if keep_comp.sum() > 1:
            report["parts_kept"] = int(keep_comp.sum())
    kept_v = keep_comp[lab] & used
    dropped_isl = (~keep_comp[lab]) & used
    n_isl = int(np.sum(~keep_comp[np.unique(lab[used])]))
    if n_isl:
        report["islands_dropped"] = n_isl
        report["island_points_dropped"] = int(dropped_isl.sum())
        report["largest_island_points"] = int(np.bincount(lab[dropped_isl]).max())
    report["components_kept"] = int(keep_comp.sum())
    if kept_v.sum() < min_points:
        raise GeometryError(f"{name}: only {int(kept_v.sum())} points remain after cleaning "
                            f"(min_points={min_points})")

    # -- compact ------------------------------------------------------------------------------------
    kv = np.flatnonzero(kept_v)
    new_of_slot = np.full(len(W), -1, np.int64)
    new_of_slot[kv] = np.arange(len(kv))
    Pk = W[kv]
    if was_mesh:
        F = new_of_slot[F]
        F = F[np.all(F >= 0, axis=1)]
    lab_k = np.unique(lab[kv], return_inverse=True)[1].ravel()
    _check_spread(Pk, name)

    # dropped-but-valid slots (islands, unreferenced) map to their nearest kept point
    slot_target = new_of_slot.copy()
    lost = np.flatnonzero(slot_target < 0)
    if len(lost):
        found = np.full(len(lost), -1, np.int64)
        if not was_mesh:
            # a cloud's: the first kept one among its nearest neighbours (sorted by distance) is its nearest kept
            # point; only those with none kept among them need a tree of the kept points (1M points: ~1 s)
            cand = new_of_slot[knn[1][lost]]
            first = np.argmax(cand >= 0, axis=1)
            found = cand[np.arange(len(lost)), first]
        rest = np.flatnonzero(found < 0)
        if len(rest):
            found[rest] = cKDTree(Pk).query(W[lost[rest]], k=1, workers=-1)[1]
        slot_target[lost] = found
    inv_s = np.full(n0, -1, np.int64)  # s.points index -> new index
    inv_s[orig] = slot_target[pos]

    # -- units -----------------------------------------------------------------------------------
    lo, hi = _lo_hi(Pk)
    ext = hi - lo
    report["height"] = float(ext[1])
    if check_units and float(ext.max()) > MAX_METRES:
        big_side = float(ext.max())
        guess = 10.0 ** -max(1, int(np.round(np.log10(big_side / 1.8))))  # to ~ a human's size in metres
        raise GeometryError(
            f"{name}: bounding box is {ext[0]:.4g} x {ext[1]:.4g} x {ext[2]:.4g} (largest side {big_side:.4g}); "
            f"o3dskin expects metres and this looks like millimetres or centimetres: pass scale={guess:g} "
            f"(or check_units=False)")

    # -- orientation and normals -------------------------------------------------------------------
    if was_mesh:
        F = _orient_mesh(Pk, F, lab_k, report)
        N = vertex_normals(Pk, F)
        report["normals"] = "from faces"
    else:
        given = s.normals[Worig[kv]] if s.normals is not None else None
        # neighbours of kept points, re-indexed (neighbours in dropped islands fall back to the point itself)
        nbr = new_of_slot[knn[1][kv]]
        nbr = np.where(nbr >= 0, nbr, np.arange(len(kv))[:, None])
        # 16 nearest points for the tangent planes
        N = _point_cloud_normals(Pk, given, estimate_normals, report, nbr[:, :_NORMAL_K], orientation=orientation)
    colors = s.colors[Worig[kv]] if s.colors is not None else None

    # -- compose with the incoming shape's own bookkeeping ---------------------------------------------
    idx_map = s.index_map[Worig[kv]]
    prev_inv = s.inverse_map  # user input -> s.points index (or -1)
    inverse = np.where(prev_inv >= 0, inv_s[np.maximum(prev_inv, 0)], -1)
    report["n_points"] = int(len(Pk))
    report["n_faces"] = int(len(F))
    return Shape(Pk, F, normals=N, colors=colors, index_map=idx_map, inverse_map=inverse, report=report,
                 name=name)
