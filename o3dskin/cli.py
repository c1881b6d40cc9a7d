"""Command line: a thin layer over the public API.  ``o3dskin --help`` lists the commands.

Every command checks its arguments before doing any work, reports failures as one line on stderr
(``o3dskin CMD: error: ...``, exit status 1; ``--traceback`` shows the Python traceback instead) and writes
its outputs atomically, so a failed run leaves no partial file. Progress bars go to stderr when it is a
terminal.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from pathlib import Path

from ._lazy import _Deferred, _install, _withdraw
from ._lazy import import_open3d_deferring_dash as _import_open3d_deferring_dash

RIG_OUTPUTS = (".npz", ".glb")
ANIMATE_OUTPUTS = (".glb", ".npz", ".gif", ".mp4", ".png")
RENDER_OUTPUTS = (".gif", ".mp4", ".png")
MOTION_INPUTS = (".bvh", ".npz", ".glb", ".gltf")
EVAL_KINDS = ("weights", "correspondence", "rig", "animation", "skeleton")


class CLIError(Exception):
    """An error reported to the user as one line."""


class Progress:
    """A text progress bar on a stream (stderr by default), drawn only when the stream is a terminal.

    Callable with ``(done, total[, item])`` (as :func:`o3dskin.synth.generate` reports), ``(stage, done,
    total)``, ``(stage, fraction)`` or ``(fraction)``; a new stage label starts a new line.
    """

    def __init__(self, label: str, stream=None, force: bool | None = None, width: int = 28):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        tty = getattr(self.stream, "isatty", lambda: False)()
        self.enabled = tty if force is None else bool(force)
        self.width = width
        self.start = time.perf_counter()
        self.stage = None
        self.open = False

    def __call__(self, *args, **kw) -> None:
        if not self.enabled:
            return
        nums = [a for a in args if isinstance(a, (int, float)) and not isinstance(a, bool)]
        strs = [a for a in args if isinstance(a, str)]
        stage = kw.get("stage") or (strs[0] if strs else None)
        if len(nums) >= 2:
            done, total = float(nums[0]), float(nums[1])
            frac = done / total if total > 0 else 1.0
            count = f" {int(nums[0])}/{int(nums[1])}"
        elif len(nums) == 1:
            frac, count = float(nums[0]), ""
            frac = frac / 100.0 if frac > 1.0 else frac
        else:
            frac, count = 0.0, ""
        frac = min(max(frac, 0.0), 1.0)
        if stage is not None and stage != self.stage and self.open:
            self.stream.write("\n")
        self.stage = stage if stage is not None else self.stage
        label = self.label + (f" {self.stage}" if self.stage else "")
        done = int(self.width * frac)
        self.stream.write(f"\r{label} [{'#' * done}{'.' * (self.width - done)}]{count} "
                          f"{time.perf_counter() - self.start:5.1f}s")
        self.open = frac < 1.0
        if not self.open:
            self.stream.write("\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.open:
            self.stream.write("\n")
            self.stream.flush()
            self.open = False


def _progress(label: str) -> Progress:
    return Progress(label)


# ------------------------------------------------------------------------------------------------ checks
def _input_file(path: str, what: str, exts=None) -> Path:
    p = Path(path)
    if not p.exists():
        raise CLIError(f"{what} not found: {p}")
    if p.is_dir():
        raise CLIError(f"{what} {p} is a folder, expected a file")
    if exts is not None and p.suffix.lower() not in exts:
        raise CLIError(f"{what} {p}: unsupported type {p.suffix or '(none)'!r}; use {' '.join(exts)}")
    return p


def _output_file(path: str, exts) -> Path:
    p = Path(path)
    if p.suffix.lower() not in exts:
        raise CLIError(f"output {p}: unsupported type {p.suffix or '(none)'!r}; use {' '.join(exts)}")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise CLIError(f"output {p}: folder {folder} does not exist")
    if p.is_dir():
        raise CLIError(f"output {p} is a folder")
    return p


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise CLIError(f"--size {s!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise CLIError(f"--size {s!r}: width and height must be in 16..8192")
    return w, h


def _fps(v) -> float | None:
    if v is None:
        return None
    if not (v > 0 and v <= 1000):
        raise CLIError(f"--fps {v}: expected a frame rate in (0, 1000]")
    return float(v)


def _load_target(path: Path):
    """A geometry file as an :class:`o3dskin.geometry.Shape` (``.glb``/``.gltf`` included)."""
    from .geometry import load_geometry

    return load_geometry(path)


def _template(name: str | None, rig_name: str | None):
    from .template import load_template

    name = name or "makehuman"
    if Path(name).suffix.lower() in (".npz", ".glb", ".gltf"):
        _input_file(name, "template")
        return load_template(name)
    return load_template(name, rig=rig_name or "game_engine")


def _motion(rig, args, template=None):
    from .animate import load_motion_for

    clip = _input_file(args.motion, "motion", MOTION_INPUTS)
    if args.map is not None and clip.suffix.lower() == ".npz":
        raise CLIError("--map applies to .bvh and .glb clips, not .npz motions (they name the bones already)")
    if args.map is not None and args.map.lower().endswith(".json"):
        _input_file(args.map, "bone map")
    return load_motion_for(rig, clip, template=template, name_map=args.map)


# ------------------------------------------------------------------------------------------------ commands
def _scaled(shape, scale: float | None):
    """``shape`` with its points times ``--scale`` (a copy; as it is without one)."""
    if scale is None:
        return shape
    if not (math.isfinite(scale) and scale > 0):
        raise CLIError(f"--scale {scale}: expected a positive number (0.001 for millimetres)")
    shape = shape.copy()
    shape.points = shape.points * float(scale)
    return shape


def _rig_ahead(a):
    """Before Open3D is imported: a point-cloud target NumPy can read (a plain binary .ply, .npy, .npz) is read
    and its cleaning started in a forked process, so that it overlaps Open3D's import and the template's loading
    (~0.5-0.8 s each for a 60k-point cloud). Returns (the scaled input, the cleaning under way) or None where this
    does not apply (meshes, other files, no fork here, anything unexpected: :func:`cmd_rig` then does it all, in
    order, with its own errors)."""
    try:
        target = Path(a.target)
        ext = target.suffix.lower()
        if ext not in (".ply", ".npy", ".npz") or not target.is_file():
            return None
        from functools import partial

        from ._parallel import fork_allowed, fork_call
        from .geometry import clean, load_geometry

        if not fork_allowed():
            return None
        raw = load_geometry(target, without_open3d=True)
        if raw is None or raw.is_mesh:
            return None
        raw = _scaled(raw, a.scale)
        return raw, fork_call(partial(clean, raw))
    except Exception:  # noqa: BLE001 - the ordinary path reports any problem
        return None


def cmd_rig(a) -> int:
    target = _input_file(a.target, "target")
    out = _output_file(a.out, RIG_OUTPUTS)
    if a.landmarks is not None:
        _input_file(a.landmarks, "landmarks file")
    ahead = getattr(a, "started", None)  # (the input read and its cleaning under way: _rig_ahead)
    tpl = _template(a.template, a.rig)
    if ahead is not None:
        shape, cleaning = ahead
        from .correspondence import prepare_template

        prepare_template(tpl)  # (while the cleaning runs in its own process)
    else:
        cleaning = None
        shape = _scaled(_load_target(target), a.scale)
    try:
        from .rig import rig as rig_fn
    except ImportError:
        raise CLIError("o3dskin.rig.rig() is not available in this version") from None
    bar = _progress("rig")
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            r = rig_fn(shape, tpl, method=a.method, landmarks=a.landmarks, seed=a.seed, progress=bar,
                       skeleton_method=a.skeleton, shared_topology=not a.ignore_topology,
                       hand_search=a.hand_search, cleaned=None if cleaning is None else cleaning.result())
    except ValueError as e:
        msg = _one_line(e)
        if "pass scale=" in msg:  # the units check: say it the command line's way
            msg = msg.replace("pass scale=", "pass --scale ").replace(" (or check_units=False)", "")
            raise CLIError(f"{target.name}: {msg.split(': ', 1)[-1]}") from None
        raise
    finally:
        bar.close()
    dt = time.perf_counter() - t0
    for w in caught:  # o3dskin's own warnings as one line each; anything else as Python shows it
        if w.category.__module__.split(".")[0] == "o3dskin":
            msg = _one_line(w.message).replace("or pass landmarks", "or pass --landmarks")
            print(f"o3dskin rig: warning: {target.name}: {msg}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    if out.suffix.lower() == ".npz":
        r.save(out)
    else:
        from .animate import export_glb  # only for .glb output: the animation stack costs ~0.4 s to import

        export_glb(r, out)
    kind = "mesh" if r.is_mesh else "point cloud"
    print(f"rigged {target.name} ({r.n_points} points, {kind}) with {tpl.name} ({len(r.bone_names)} bones, "
          f"method {a.method}) in {dt:.1f} s -> {out.resolve()}")
    return 0


def cmd_animate(a) -> int:
    from .animate import load_rig, write_animation

    rig_path = _input_file(a.rig_file, "rig", (".npz", ".glb", ".gltf"))
    out = _output_file(a.out, ANIMATE_OUTPUTS)
    size = _size(a.size)
    fps = _fps(a.fps)
    rig = load_rig(rig_path)
    tpl = _template(a.template, None) if a.template else None
    motion = _motion(rig, a, tpl)
    bar = _progress("animate")
    try:
        write_animation(rig, motion, out, fps=fps, frames=a.frames, size=size, skeleton=a.skeleton,
                        scale_root=not a.no_scale_root, template=tpl, progress=bar)
    finally:
        bar.close()
    print(f"played {Path(a.motion).name} on {rig_path.name} -> {out.resolve()}")
    return 0


def cmd_render(a) -> int:
    a.template = getattr(a, "template", None)
    out = _output_file(a.out, RENDER_OUTPUTS)
    a.out = str(out)
    return cmd_animate(a)


def cmd_view(a) -> int:
    from .animate import load_rig, view_rig

    rig_path = _input_file(a.rig_file, "rig", (".npz", ".glb", ".gltf"))
    if a.screenshot is not None:
        _output_file(a.screenshot, (".png",))
    size = _size(a.size)
    fps = _fps(a.fps)
    rig = load_rig(rig_path)
    if a.bone is not None and a.bone not in rig.bone_names:
        close = [b for b in rig.bone_names if a.bone.lower() in b.lower()][:8]
        hint = f"; did you mean {', '.join(close)}?" if close else f"; bones: {', '.join(rig.bone_names[:10])} ..."
        raise CLIError(f"--bone {a.bone!r}: no such bone in {rig_path.name}{hint}")
    tpl = _template(a.template, None) if a.template else None
    motion = _motion(rig, a, tpl) if a.motion else None
    view_rig(rig, motion, bone=a.bone, fps=fps, frames=a.frames, scale_root=not a.no_scale_root, template=tpl,
             screenshot=a.screenshot, frames_to_run=a.screenshot_frames, size=size)
    if a.screenshot:
        print(f"screenshot -> {Path(a.screenshot).resolve()}")
    return 0


def cmd_synth(a) -> int:
    from .synth import KINDS, generate

    kinds = a.kinds.split(",") if a.kinds else list(KINDS)
    styles = a.styles.split(",") if a.styles else None
    bar = _progress("synth")
    try:
        paths = generate(a.n, a.out, seed=a.seed, kinds=kinds, styles=styles, progress=bar)
    finally:
        bar.close()
    print(f"wrote {len(paths)} cases (.npz ground truth + .ply geometry) to {Path(a.out).resolve()}")
    return 0


def benchmarks_dir() -> Path:
    """The source tree's ``benchmarks/`` folder (the benchmark scripts are not installed with the package)."""
    env = os.environ.get("O3DSKIN_BENCHMARKS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "benchmarks"


def cmd_eval(a) -> int:
    import runpy

    d = benchmarks_dir()
    script = d / f"bench_{a.kind}.py"
    if not script.is_file():
        have = sorted(p.stem[len("bench_"):] for p in d.glob("bench_*.py")) if d.is_dir() else []
        where = f"{d} has {', '.join(have)}" if have else f"no benchmark scripts found in {d}"
        raise CLIError(f"no benchmark script for {a.kind!r} ({where}); the scripts live in the source "
                       "repository's benchmarks/ folder (set O3DSKIN_BENCHMARKS to point elsewhere)")
    rest = list(a.args)
    if rest and rest[0] == "--":
        rest = rest[1:]
    old_argv, old_path = sys.argv, list(sys.path)
    sys.argv = [str(script), *rest]
    sys.path.insert(0, str(d))
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as e:
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    finally:
        sys.argv = old_argv
        sys.path[:] = old_path
    return 0


def cmd_demo(a) -> int:
    from . import demo

    bar = _progress("rig")
    try:
        return demo.run(a.out, seed=a.seed, quick=a.quick, progress=bar)
    finally:
        bar.close()


# ------------------------------------------------------------------------------------------------ parser
def _motion_options(p, required: bool) -> None:
    p.add_argument("--motion", "-m", required=required, metavar="CLIP",
                   help="motion clip: .bvh (retargeted onto the template skeleton), .npz (AMASS-style) or .glb")
    p.add_argument("--map", default=None, metavar="MAP",
                   help="bone map for BVH/glTF clips: a built-in map name or a JSON file {clip_joint: bone}")
    p.add_argument("--fps", type=float, default=None, help="resample the clip to this frame rate")
    p.add_argument("--frames", default=None, metavar="A:B", help="frames to play (Python slice, after --fps)")
    p.add_argument("--template", default=None,
                   help="the rig's template (default: found from the rig file, else the rig itself)")
    p.add_argument("--no-scale-root", action="store_true",
                   help="do not scale the root translation by the target/template leg-length ratio")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="o3dskin", description="Make any human-like mesh or point cloud ready to animate.")
    p.add_argument("--version", action="version", version=f"o3dskin {__version__}")
    p.add_argument("--traceback", action="store_true", help="show Python tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("rig", help="rig a mesh or point cloud from a template",
                       description="Transfer the template's skinning weights and skeleton to TARGET and recover "
                                   "its rest pose; write the rigged target (.npz, or rigged glTF .glb).")
    r.add_argument("target", help="mesh or point cloud (.ply .obj .off .stl .glb .pcd .xyz .npy .npz ...)")
    r.add_argument("--template", "-t", default=None,
                   help="'makehuman' (default), a template .npz or a rigged .glb")
    r.add_argument("--rig", default="game_engine", choices=("game_engine", "cmu_mb", "mixamo"),
                   help="rig of the embedded MakeHuman template (default game_engine)")
    r.add_argument("--landmarks", default=None, metavar="FILE", help="optional landmark correspondences")
    r.add_argument("--method", default="refined", choices=("p2p", "functional", "coordinate", "refined"),
                   help="weight-transfer method (default refined)")
    r.add_argument("--skeleton", default="auto", choices=("auto", "functional", "p2p", "registration"),
                   help="skeleton-transfer method (default auto: the ring regressor through the map where the map "
                        "is known vertex for vertex, else the registered template's joints; functional: the ring "
                        "regressor through the functional map)")
    r.add_argument("--ignore-topology", action="store_true",
                   help="map a target with the template's own vertices and triangles automatically too (it is "
                        "otherwise mapped vertex for vertex)")
    r.add_argument("--no-hand-search", dest="hand_search", action="store_false",
                   help="skip the search for better-turned hands (each registered hand tried turned about its "
                        "wrist, kept turned where the target says so) and better-posed arms (an arm that leaves "
                        "the target near its shoulder unexplained): ~0.3-0.6 s faster, hands and fingers "
                        "placed less well on scans")
    r.add_argument("--scale", type=float, default=None,
                   help="multiply the target's coordinates by this first: o3dskin works in metres (0.001 for a "
                        "scan in millimetres, 0.01 for centimetres); the rig is written in metres")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", "-o", required=True, help="output rig: .npz or .glb")
    r.set_defaults(func=cmd_rig, ahead=_rig_ahead)

    an = sub.add_parser("animate", help="play a motion on a rigged target and write .glb/.npz/.gif/.mp4",
                        description="Play CLIP on RIG. Outputs: .glb (rigged glTF with the animation), .npz "
                                    "(points (F, n, 3), faces, fps), .gif/.mp4 (rendered preview), .png (frame).")
    an.add_argument("rig_file", metavar="RIG", help="rigged target (.npz from `o3dskin rig`, or a rigged .glb)")
    _motion_options(an, required=True)
    an.add_argument("--size", default="640x480", help="preview size WIDTHxHEIGHT (default 640x480)")
    an.add_argument("--skeleton", action="store_true", help="draw the bones in previews")
    an.add_argument("--out", "-o", required=True, help="output: .glb .npz .gif .mp4 .png")
    an.set_defaults(func=cmd_animate)

    v = sub.add_parser("view", help="play a motion on a rig in an Open3D window",
                       description="Interactive player: space play/pause, arrows step, [ ] jump, K skeleton, "
                                   "B/C weight colours, G segments, Q quit.")
    v.add_argument("rig_file", metavar="RIG", help="rigged target (.npz or .glb)")
    _motion_options(v, required=False)
    v.add_argument("--bone", default=None, help="start with the weight colours of this bone")
    v.add_argument("--size", default="1024x768", help="window size WIDTHxHEIGHT")
    v.add_argument("--screenshot", default=None, metavar="PNG",
                   help="play a few frames, save the window to PNG and exit (works without a screen)")
    v.add_argument("--screenshot-frames", type=int, default=None, help="frames to play before the screenshot")
    v.set_defaults(func=cmd_view)

    rd = sub.add_parser("render", help="render a motion on a rig to .gif/.mp4/.png, headless")
    rd.add_argument("rig_file", metavar="RIG", help="rigged target (.npz or .glb)")
    _motion_options(rd, required=True)
    rd.add_argument("--size", default="640x480", help="image size WIDTHxHEIGHT (default 640x480)")
    rd.add_argument("--skeleton", action="store_true", help="draw the bones")
    rd.add_argument("--out", "-o", required=True, help="output: .gif, .mp4 (needs o3dskin[mp4]) or .png")
    rd.set_defaults(func=cmd_render)

    s = sub.add_parser("synth", help="generate targets with ground truth (tests, benchmarks)")
    s.add_argument("--n", type=int, default=12, help="number of cases (default 12)")
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--kinds", default=None, help="comma list of same,remeshed,cloud (default all, cycled)")
    s.add_argument("--styles", default=None, help="comma list of apose,relaxed,raised,action,contact,walk")
    s.set_defaults(func=cmd_synth)

    e = sub.add_parser("eval", help="run a benchmark (benchmarks/bench_KIND.py of the source tree)",
                       description="Run benchmarks/bench_KIND.py; arguments after KIND go to the script.")
    e.add_argument("kind", choices=EVAL_KINDS)
    e.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the benchmark script")
    e.set_defaults(func=cmd_eval)

    d = sub.add_parser("demo", help="the main job on the embedded template and bundled data")
    d.add_argument("--out", "-o", default="o3dskin-demo", help="output folder (default ./o3dskin-demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--quick", action="store_true", help="smaller targets, fewer frames")
    d.set_defaults(func=cmd_demo)
    return p


def _one_line(e: BaseException) -> str:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    msg = " ".join(str(msg).split())
    return msg or type(e).__name__


# numpy submodules SciPy's array-API layer touches while it imports (it copies numpy's whole namespace) and no
# command uses: f2py (~0.1 s, it compiles ~60 regular expressions), testing (unittest and friends), ma
_UNUSED_NUMPY = ("f2py", "testing", "ma")


def _defer_unused_numpy() -> list:
    """Stand-ins for :data:`_UNUSED_NUMPY` (until :func:`_withdraw`)."""
    import numpy

    return _install([_Deferred("numpy." + m) for m in _UNUSED_NUMPY
                     if "numpy." + m not in sys.modules and m not in vars(numpy)])


def _defer_unused_scipy() -> list:
    """Stand-ins for the parts of ``scipy.spatial`` its ``__init__`` imports and no command uses: ``distance``
    (which imports ``scipy.special``) and ``transform`` (~0.08 s of a command's start-up, before the cleaning is
    forked off; until :func:`_withdraw`, which leaves them as the package's attributes). ``geometric_slerp``'s
    ``euclidean`` resolves to the real one on first use."""
    if "scipy.spatial" in sys.modules:
        return []
    distance = _Deferred("scipy.spatial.distance")
    distance.euclidean = _Deferred("scipy.spatial.distance", "euclidean")  # (taken at import: stays deferred)
    return _install([distance, _Deferred("scipy.spatial.transform")])


def main(argv=None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if not getattr(a, "func", None):
        parser.print_help()
        return 2
    stubs, kept = (_defer_unused_numpy(), _defer_unused_scipy()) if "scipy" not in sys.modules else ([], [])
    try:
        try:
            if stubs:
                import scipy.sparse  # noqa: F401 - (SciPy's array-API layer copies numpy's namespace now)
            a.started = a.ahead(a) if getattr(a, "ahead", None) else None  # (work that can overlap the imports)
            _import_open3d_deferring_dash()
        finally:
            _withdraw(stubs)
            _withdraw(kept, keep_attributes=True)
        return _dispatch(a)
    finally:  # work started ahead and not taken (the command failed first) is stopped, not left running
        if getattr(a, "started", None) is not None:
            a.started[-1].cancel()


def _dispatch(a) -> int:
    if a.traceback:
        return int(a.func(a) or 0)
    try:
        return int(a.func(a) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"o3dskin {a.command}: error: out of memory (try --frames or a lower --fps)", file=sys.stderr)
        return 1
    except (CLIError, ValueError, OSError, KeyError, RuntimeError, TypeError, ImportError) as e:
        print(f"o3dskin {a.command}: error: {_one_line(e)}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - anything else is a bug: still one line, with a pointer
        print(f"o3dskin {a.command}: internal error: {type(e).__name__}: {_one_line(e)} "
              "(rerun with --traceback and report it)", file=sys.stderr)
        return 1


def run() -> None:
    """The ``o3dskin`` command: :func:`main`, then the process ends at once — its outputs are written and closed,
    and tearing down the interpreter (Open3D, SciPy, the arrays of a rig) only adds 0.2-0.3 s to every command."""
    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            code = code or 1
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
