"""The bad-input corpus: good inputs built at test time, and faults that break copies of them.

:func:`build_inputs` writes the *pristine* inputs once per session (all tiny: 160x120 pixels, six
frames), from ``directfusion.fixtures`` and a few files written here:

============== ==============================================================================
placeholder    what
============== ==============================================================================
capture        registered capture folder (depth on the colour grid: what track/fuse read)
capture_d415   unregistered capture folder (depth in ``left``, colour in ``rgb``: align's input)
tum            TUM RGB-D folder (rgb.txt, depth.txt 5 ms later, groundtruth.txt) of ``capture``
rig            rig file of ``capture`` (registered, three cameras with extrinsics)
rig_d415       rig file of ``capture_d415``
trajectory     ground truth of ``capture`` (TUM format; also evaluate's ``--gt``)
estimate       a perturbed copy of ``trajectory`` (evaluate's estimate)
recording      the real D435 ``.bag`` (copied from the shared data only when a case needs it)
recording_db3  a RealSense ``.db3`` written here through ``rs.software_device`` + ``rs.recorder``
board          rendered board images when ``directfusion.fixtures.boards`` exists, else None
surfel_map     a surfel map (``map.ply``) of a plane in front of the trajectory's first camera
out            an output folder (does not exist yet)
out_file       an output file (its folder does not exist yet); ``{out_file:json}`` picks the suffix
============== ==============================================================================

Each placeholder has a *kind* (:data:`KINDS`: ``capture``, ``tum``, ``rig``, ``trajectory``,
``recording``, ``board``, ``out_dir``, ``out_file``). A :class:`Fault` breaks one input of its kind:
the harness copies the pristine input into the case folder and calls ``fault.make(ctx)``, which
edits that copy (or points the placeholder elsewhere) and says which strings name the culprit in
the error message. Faults never touch the pristine inputs, and the case's inputs are checksummed
*after* the fault is applied: the command must leave the broken input exactly as it found it.

Add a fault: write ``def _my_fault(ctx) -> Effect`` and append
``Fault("my-fault", KIND, "what it does", _my_fault, problem=r"regex of the expected problem",
level=...)`` to :data:`FAULTS`. ``level`` says when a command meets it: ``"open"`` (opening or
parsing the input, before any output: nothing may be written), ``"frames"`` (decoding frame
pixels: only commands that read frames see it; outputs written before it must be complete files)
or ``"write"`` (writing outputs).
"""

from __future__ import annotations

import os
import shutil
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import yaml

__all__ = [
    "KINDS",
    "PLACEHOLDER_KINDS",
    "Inputs",
    "build_inputs",
    "FaultContext",
    "Effect",
    "NotApplicable",
    "Sandbox",
    "Fault",
    "FAULTS",
    "fault_by_name",
    "small_rigs",
]

#: kinds of input a fault can break, and what the placeholders of each kind are
KINDS = ("capture", "tum", "rig", "trajectory", "recording", "board", "out_dir", "out_file")
PLACEHOLDER_KINDS = {
    "capture": "capture",
    "capture_d415": "capture",
    "tum": "tum",
    "rig": "rig",
    "rig_d415": "rig",
    "trajectory": "trajectory",
    "estimate": "trajectory",
    "recording": "recording",
    "recording_db3": "recording",
    "board": "board",
    "surfel_map": "map",  # no faults of its own yet: the PLY reader has its fuzz tests
    "out": "out_dir",
    "out_file": "out_file",
}

FRAMES = 6
SCALE = 0.25  # of the d415-paper rig: 160x120
TUM_T0 = 1305031229.5  # TUM-like Unix timestamps
TUM_DEPTH_OFFSET = 0.005


# ------------------------------------------------------------------------------------------------
# pristine inputs
# ------------------------------------------------------------------------------------------------
@dataclass
class Inputs:
    """The pristine good inputs (never modified after :func:`build_inputs`)."""

    root: Path
    capture: Path
    capture_d415: Path
    tum: Path
    rig: Path
    rig_d415: Path
    trajectory: Path
    estimate: Path
    recording_db3: Path | None
    board: Path | None
    recording_source: Callable[[], Path] | None = None  # returns the real .bag (may skip the test)
    unavailable: dict[str, str] = field(default_factory=dict)  # placeholder -> why it is None
    surfel_map: Path | None = None

    def path(self, placeholder: str) -> Path | None:
        if placeholder == "recording":
            return None if self.recording_source is None else self.recording_source()
        return getattr(self, placeholder)


def small_rigs():
    """``(d415, registered)``: the d415-paper rig scaled to 160x120, and its registered form."""
    from directfusion.camera import Intrinsics
    from directfusion.fixtures import d415_rig
    from directfusion.rig import Rig

    r = d415_rig()

    def scale(k):
        return Intrinsics(int(round(k.width * SCALE)), int(round(k.height * SCALE)), k.fx * SCALE, k.fy * SCALE,
                          (k.cx + 0.5) * SCALE - 0.5, (k.cy + 0.5) * SCALE - 0.5, k.distortion)

    small = Rig({n: scale(c.intrinsics) for n, c in r.cameras.items()}, r.depth_camera, r.color_camera,
                r.depth_scale, r.T_ref_cam, r.reference, "robustness d415 160x120")
    return small, small.registered_to_color("robustness registered 160x120")


def build_inputs(root: Path, recording_source: Callable[[], Path] | None = None) -> Inputs:
    """Write every pristine input under ``root`` (about 0.3 s)."""
    from directfusion.fixtures import SyntheticCapture, SyntheticRoom, TrajectoryConfig, loop_trajectory
    from directfusion.fixtures.captures import write_synthetic_capture
    from directfusion.io.atomic import atomic_write_text
    from directfusion.io.trajectory import Trajectory, write_tum

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    d415, reg = small_rigs()
    room = SyntheticRoom(0)
    full = loop_trajectory(room, TrajectoryConfig(frames=300, fps=30.0), seed=0)
    traj = Trajectory(full.timestamps[:FRAMES].copy(), full.poses[:FRAMES].copy())
    cap_reg = SyntheticCapture(seed=0, form="registered", rig=reg, room=room, trajectory=traj)
    cap_d415 = SyntheticCapture(seed=0, form="d415", rig=d415, room=room, trajectory=traj)
    capture = write_synthetic_capture(cap_reg, root / "capture", name="robustness-registered")
    capture_d415 = write_synthetic_capture(cap_d415, root / "capture_d415", name="robustness-d415")
    rig = root / "rig.yaml"
    atomic_write_text(rig, reg.to_yaml())
    rig_d415 = root / "rig_d415.yaml"
    atomic_write_text(rig_d415, d415.to_yaml())
    trajectory = root / "trajectory.tum"
    write_tum(trajectory, traj, header="robustness corpus: ground truth of capture/")
    rng = np.random.default_rng(8)
    est_poses = traj.poses.copy()
    est_poses[:, :3, 3] += rng.normal(0, 0.005, (FRAMES, 3))
    estimate = root / "estimate.tum"
    write_tum(estimate, Trajectory(traj.timestamps, est_poses), header="robustness corpus: perturbed estimate")
    tum = _write_tum_folder(root / "tum", cap_reg, traj)
    db3 = None
    try:
        db3 = write_db3(root / "recording.db3", cap_d415)
    except Exception:  # noqa: BLE001 - pyrealsense2 without recorder support: db3 faults skip
        db3 = None
    unavailable: dict[str, str] = {}
    if db3 is None:
        unavailable["recording_db3"] = "pyrealsense2 could not write a .db3 here"
    board = _write_boards(root / "board", unavailable)
    surfel_map = _write_surfel_map(root / "map.ply", traj.poses[0])
    return Inputs(root, capture, capture_d415, tum, rig, rig_d415, trajectory, estimate, db3, board, recording_source,
                  unavailable, surfel_map)


def _write_surfel_map(out: Path, T_world_cam: np.ndarray) -> Path:
    """A 60x60 grid of 1 cm surfels on a plane 1 m in front of ``T_world_cam``, facing it."""
    from directfusion.io.ply import SurfelCloud, write_surfel_ply

    g = (np.arange(60) - 29.5) * 0.01
    x, y = np.meshgrid(g, g)
    pc = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], 1)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    n = len(pc)
    cloud = SurfelCloud((pc @ R.T + t).astype(np.float32), np.tile(-R[:, 2], (n, 1)).astype(np.float32),
                        np.tile(np.array([200, 120, 60], np.uint8), (n, 1)), np.full(n, 0.008, np.float32),
                        np.full(n, 5.0, np.float32))
    write_surfel_ply(out, cloud, comment="robustness corpus: a plane in front of the first camera")
    return out


def _write_tum_folder(out: Path, cap, traj) -> Path:
    from directfusion.io.images import write_color, write_depth
    from directfusion.io.trajectory import Trajectory, write_tum

    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    rgb_lines = ["# color images", "# file: 'robustness corpus (synthetic room)'", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: 'robustness corpus (synthetic room)'", "# timestamp filename"]
    for i in range(len(cap)):
        f = cap.frame(i)
        t = TUM_T0 + f.timestamp
        td = t + TUM_DEPTH_OFFSET
        write_color(out / "rgb" / f"{t:.6f}.png", f.color)
        write_depth(out / "depth" / f"{td:.6f}.png", f.depth)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    write_tum(out / "groundtruth.txt", Trajectory(traj.timestamps + TUM_T0, traj.poses),
              header="ground truth trajectory (robustness corpus)\ntimestamp tx ty tz qx qy qz qw")
    return out


def write_db3(path: Path, cap) -> Path:
    """A RealSense ``.db3`` recording (depth Z16 + colour RGB8) of ``cap``'s frames, via the SDK."""
    import pyrealsense2 as rs

    rig = cap.rig

    def rs_intr(k):
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = k.width, k.height, k.fx, k.fy, k.cx, k.cy
        i.model, i.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        return i

    dev = rs.software_device()
    sensors, profiles = [], []
    for name, k, stream, fmt, bpp, uid in (("Stereo Module", rig.depth, rs.stream.depth, rs.format.z16, 2, 0),
                                           ("RGB Camera", rig.color, rs.stream.color, rs.format.rgb8, 3, 1)):
        s = dev.add_sensor(name)
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = stream, 0, uid, k.width, k.height, 30, bpp, fmt
        vs.intrinsics = rs_intr(k)
        profiles.append(s.add_video_stream(vs))
        sensors.append(s)
    sensors[0].add_read_only_option(rs.option.depth_units, float(rig.depth_scale))
    T = rig.T_color_depth
    ext = rs.extrinsics()
    ext.rotation = [float(v) for v in T[:3, :3].T.reshape(-1)]  # column-major
    ext.translation = [float(v) for v in T[:3, 3]]
    profiles[0].register_extrinsics_to(profiles[1], ext)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rs.recorder(str(path), dev)
    queues = [rs.frame_queue(32), rs.frame_queue(32)]
    for s, p, q in zip(sensors, profiles, queues):
        s.open(p)
        s.start(q)
    for i in range(len(cap)):
        f = cap.frame(i)
        for s, p, img in ((sensors[0], profiles[0], f.depth), (sensors[1], profiles[1], f.color)):
            fr = rs.software_video_frame()
            fr.pixels = np.ascontiguousarray(img)
            fr.stride = img.shape[1] * img.itemsize * (img.shape[2] if img.ndim == 3 else 1)
            fr.bpp = img.itemsize * (img.shape[2] if img.ndim == 3 else 1)
            fr.timestamp = f.timestamp * 1000.0
            fr.domain = rs.timestamp_domain.hardware_clock
            fr.frame_number = i
            fr.profile = p.as_video_stream_profile()
            s.on_video_frame(fr)
    for s in sensors:
        s.stop()
        s.close()
    del rec
    return path


BOARD_SPEC = "9x6@0.025"  # the board of the calibrate variant in commands.py


def _write_boards(out: Path, unavailable: dict[str, str]) -> Path | None:
    """Six rgb views of a 9x6 board (calibration stage's renderer), when it is on this branch."""
    try:
        from directfusion.fixtures.boards import write_board_folders  # branch calib
    except ImportError:
        unavailable["board"] = "the board renderer (fixtures/boards.py, branch calib) is not on this branch yet"
        return None
    try:
        folders = write_board_folders(out, board=BOARD_SPEC, n_views=6, cameras=["rgb"], seed=2)
    except Exception as e:  # noqa: BLE001 - an API change must not break every other case
        unavailable["board"] = f"fixtures.boards.write_board_folders failed: {type(e).__name__}: {e}"
        return None
    return Path(folders["rgb"])


# ------------------------------------------------------------------------------------------------
# faults
# ------------------------------------------------------------------------------------------------
class NotApplicable(Exception):
    """Raised by a fault's ``make`` when it cannot break this input (e.g. no folder to nest in)."""


@dataclass(frozen=True)
class Sandbox:
    """A filesystem condition the runner must create around the command.

    * ``readonly``: ``path`` (a folder) is read-only. chmod when not root; as root (where chmod does
      not stop writes) a read-only tmpfs in a private mount namespace (``unshare -rm``).
    * ``full``: ``path`` (a folder) is a tmpfs with ``free`` bytes left (``unshare -rm``).
    * ``enospc``: in-process, every write under ``path`` fails with ENOSPC once ``free`` bytes
      have been written (an injected write failure).
    """

    mode: str
    path: Path
    free: int = 0


@dataclass
class Effect:
    """What a fault did: strings that name the culprit (any one must be in the message), a sandbox."""

    names: tuple[str, ...]
    sandbox: Sandbox | None = None
    note: str = ""


@dataclass
class FaultContext:
    """What a fault's ``make`` sees.

    ``target``: the placeholder it breaks (e.g. ``"capture_d415"``); ``values``: placeholder ->
    argument string, editable (output faults repoint ``values["out"]``); ``path``: the case's copy
    of the target input (or the output path); ``primary``: the variant's first input placeholder.
    """

    case_dir: Path
    target: str
    values: dict[str, str]
    inputs: Inputs
    primary: str | None
    rng: np.random.Generator

    @property
    def path(self) -> Path:
        return Path(self.values[self.target])


@dataclass(frozen=True)
class Fault:
    """A way to break an input of kind ``kind`` (or any of a tuple of kinds); see the module docs."""

    name: str
    kind: str | tuple[str, ...]
    description: str
    make: Callable[[FaultContext], Effect]
    problem: str  # regex (case-insensitive) the error message must match
    level: str = "open"  # open | frames | write
    subprocess: bool = False  # a representative case: run in a real subprocess
    needs: tuple[str, ...] = ()  # capabilities: "unshare"

    def __post_init__(self):
        assert all(k in KINDS for k in self.kinds), self.kind
        assert self.level in ("open", "frames", "write"), self.level

    @property
    def kinds(self) -> tuple[str, ...]:
        return (self.kind,) if isinstance(self.kind, str) else tuple(self.kind)


# -- helpers on capture folders ------------------------------------------------------------------
def _records(capture: Path) -> list[list[str]]:
    lines = (capture / "frames.txt").read_text().splitlines()
    return [ln.split() for ln in lines if ln.strip() and not ln.startswith("#")]


def _write_records(capture: Path, recs: list[list[str]]) -> None:
    (capture / "frames.txt").write_text("# index timestamp color_path depth_path\n"
                                        + "".join(" ".join(r) + "\n" for r in recs))


def _image_of(ctx: FaultContext, which: str, index: int) -> Path:
    p = ctx.path
    if (p / "frames.txt").is_file():
        rec = _records(p)[index]
        return p / (rec[2] if which == "color" else rec[3])
    if (p / "rgb.txt").is_file():  # TUM folder
        lst = "rgb.txt" if which == "color" else "depth.txt"
        rows = [ln.split() for ln in (p / lst).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        return p / rows[index][1]
    raise NotApplicable(f"{p} is neither a capture folder nor a TUM folder")


def _rel_names(path: Path, base: Path) -> tuple[str, ...]:
    """Acceptable ways for a message to name ``path``: its relative path or its absolute path."""
    names = {str(path)}
    try:
        names.add(str(path.relative_to(base)))
    except ValueError:
        pass
    return tuple(sorted(names, key=len))


# -- image faults --------------------------------------------------------------------------------
def _png_truncated(ctx):
    f = _image_of(ctx, "color", 2)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    return Effect(_rel_names(f, ctx.path))


def _png_zero_byte(ctx):
    f = _image_of(ctx, "depth", 1)
    f.write_bytes(b"")
    return Effect(_rel_names(f, ctx.path))


def _png_not_an_image(ctx):
    f = _image_of(ctx, "color", 3)
    f.write_text("this is not a PNG: a text file that was given a .png name\n")
    return Effect(_rel_names(f, ctx.path))


def _png_corrupt_data(ctx):
    """Bit rot: 32 bytes inverted in the middle of the first IDAT chunk (CRC now wrong, IEND kept)."""
    f = _image_of(ctx, "color", 4)
    b = bytearray(f.read_bytes())
    i = b.find(b"IDAT")
    n = struct.unpack(">I", b[i - 4:i])[0]
    mid = i + 4 + n // 2
    for k in range(mid, min(mid + 32, i + 4 + n)):
        b[k] ^= 0xFF
    f.write_bytes(bytes(b))
    return Effect(_rel_names(f, ctx.path))


def _write_raw_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    path.write_bytes(buf.tobytes())


def png_claiming(width: int, height: int, payload: int = 1_100_000) -> bytes:
    """A well-formed 8-bit RGB PNG (valid chunks and CRCs) whose header claims ``width`` x ``height``
    with only ``payload`` bytes of data: what a decoder allocates the full size for before it finds
    the data missing (a 1.1 MB file claiming 20000x20000 cost 2.4 GB and 10-25 s)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    data = np.random.default_rng(0).bytes(payload)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


def _png_header_huge(ctx):
    f = _image_of(ctx, "color", 3)
    f.write_bytes(png_claiming(20000, 20000))
    return Effect(_rel_names(f, ctx.path))


def _depth_8bit(ctx):
    f = _image_of(ctx, "depth", 1)
    d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    _write_raw_png(f, (d >> 8).astype(np.uint8))
    return Effect(_rel_names(f, ctx.path))


def _color_16bit(ctx):
    f = _image_of(ctx, "color", 1)
    c = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    _write_raw_png(f, c.astype(np.uint16) * 257)
    return Effect(_rel_names(f, ctx.path))


def _image_wrong_size(ctx):
    f = _image_of(ctx, "color", 2)
    c = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    _write_raw_png(f, cv2.resize(c, (c.shape[1] // 2, c.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return Effect(_rel_names(f, ctx.path))


def _color_depth_swapped(ctx):
    p = ctx.path
    if (p / "frames.txt").is_file():
        recs = _records(p)
        for r in recs:
            r[2], r[3] = r[3], r[2]
        _write_records(p, recs)
        names = tuple(n for r in recs[:1] for n in (r[2], r[3]))
        return Effect(names + tuple(str(p / n) for n in names))
    if (p / "rgb.txt").is_file():
        rgb, dep = (p / "rgb.txt").read_text(), (p / "depth.txt").read_text()
        (p / "rgb.txt").write_text(dep)
        (p / "depth.txt").write_text(rgb)
        first = [ln.split()[1] for ln in dep.splitlines() if ln.strip() and not ln.startswith("#")][0]
        return Effect((first, str(p / first)))
    raise NotApplicable("no index to swap")


# -- index faults ----------------------------------------------------------------------------------
def _index_missing_file(ctx):
    f = _image_of(ctx, "depth", 3)
    f.unlink()
    return Effect(_rel_names(f, ctx.path))


def _index_path_escapes(ctx):
    p = ctx.path
    if not (p / "frames.txt").is_file():
        raise NotApplicable("not a capture folder")
    recs = _records(p)
    recs[1][2] = "../outside/000001.png"
    _write_records(p, recs)
    return Effect(("frames.txt",))


def _timestamps_duplicate(ctx):
    p = ctx.path
    if (p / "frames.txt").is_file():
        recs = _records(p)
        recs[3][1] = recs[2][1]
        _write_records(p, recs)
        return Effect(("frames.txt",))
    return _tum_timestamps(ctx, duplicate=True)


def _timestamps_nonmonotonic(ctx):
    p = ctx.path
    if (p / "frames.txt").is_file():
        recs = _records(p)
        recs[2][1], recs[3][1] = recs[3][1], recs[2][1]
        _write_records(p, recs)
        return Effect(("frames.txt",))
    return _tum_timestamps(ctx, duplicate=False)


def _tum_timestamps(ctx, duplicate: bool):
    """rgb.txt with a duplicated (or out-of-order) timestamp; the reader names the folder or list."""
    p = ctx.path
    lines = (p / "rgb.txt").read_text().splitlines()
    body = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    a, b = body[2], body[3]
    ta, pa = lines[a].split()
    tb, pb = lines[b].split()
    if duplicate:
        lines[b] = f"{ta} {pb}"
    else:
        lines[a], lines[b] = lines[b], lines[a]
    (p / "rgb.txt").write_text("\n".join(lines) + "\n")
    return Effect(("rgb.txt", str(p)))


def _index_garbage(ctx):
    p = ctx.path
    if (p / "frames.txt").is_file():
        recs = _records(p)
        recs[2][1] = "0.0667s"
        _write_records(p, recs)
        return Effect(("frames.txt",))
    lines = (p / "rgb.txt").read_text().splitlines()
    body = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    t, path = lines[body[2]].split()
    lines[body[2]] = f"{t[:-3]}x{t[-2:]} {path}"
    (p / "rgb.txt").write_text("\n".join(lines) + "\n")
    return Effect(("rgb.txt",))


def _frame_count_mismatch(ctx):
    p = ctx.path / "capture.yaml"
    meta = yaml.safe_load(p.read_text())
    meta["frames"] = int(meta["frames"]) + 3
    p.write_text(yaml.safe_dump(meta, sort_keys=False))
    return Effect(("capture.yaml",))


def _capture_yaml_corrupt(ctx):
    p = ctx.path / "capture.yaml"
    p.write_text(p.read_text().replace("frames:", "frames: [", 1))
    return Effect(("capture.yaml",))


def _capture_yaml_wrong_schema(ctx):
    p = ctx.path / "capture.yaml"
    p.write_text(p.read_text().replace("directfusion.capture/1", "directfusion.capture/7"))
    return Effect(("capture.yaml",))


def _capture_incomplete(ctx):
    (ctx.path / "capture.yaml").unlink()
    return Effect((str(ctx.path), ctx.path.name))


def _capture_interrupted(ctx):
    """What a run killed while writing frames leaves: CaptureWriter opened, 3 frames, no finish()."""
    from directfusion.io.capture_folder import CaptureFolder, CaptureWriter

    p = ctx.path
    src = CaptureFolder(p)
    frames = [src.frame(i) for i in range(3)]
    shutil.rmtree(p)
    w = CaptureWriter(p, src.rig)
    for f in frames:
        w.write_frame(f)
    return Effect((str(p), p.name))


def _capture_rig_corrupt(ctx):
    if any(PLACEHOLDER_KINDS[k] == "rig" for k in ctx.values if k in PLACEHOLDER_KINDS):
        raise NotApplicable("the variant passes --rig, which replaces the capture's own rig.yaml")
    p = ctx.path / "rig.yaml"
    p.write_text(p.read_text().replace("depth_scale: 0.001", "depth_scale: -0.001"))
    return Effect(("rig.yaml",))


def _folder_empty(ctx):
    p = ctx.path
    shutil.rmtree(p)
    p.mkdir()
    return Effect((str(p), p.name))


def _path_missing(ctx):
    p = ctx.path
    if p.is_dir():
        shutil.rmtree(p)
    else:
        p.unlink()
    return Effect((str(p), p.name))


def _tum_assoc_garbage(ctx):
    p = ctx.path
    rgb = [ln.split() for ln in (p / "rgb.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    dep = [ln.split() for ln in (p / "depth.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    lines = [f"{a[0]} {a[1]} {b[0]} {b[1]}" for a, b in zip(rgb, dep)]
    lines[3] = lines[3].replace(dep[3][0] + " ", "NaNx ", 1)
    (p / "associations.txt").write_text("\n".join(lines) + "\n")
    return Effect(("associations.txt",))


# -- rig faults --------------------------------------------------------------------------------------
def _rig_file(ctx) -> Path:
    p = ctx.path
    if p.is_dir():
        p = p / "rig.yaml"
    return p


def _edit_rig(ctx, edit: Callable[[dict], None]) -> Effect:
    f = _rig_file(ctx)
    d = yaml.safe_load(f.read_text())
    edit(d)
    f.write_text(yaml.safe_dump(d, sort_keys=False, default_flow_style=None))
    return Effect((f.name, str(f)))


def _rig_yaml_corrupt(ctx):
    f = _rig_file(ctx)
    f.write_text(f.read_text().replace("cameras:", "cameras: {", 1))
    return Effect((f.name, str(f)))


def _first_cam(d: dict) -> dict:
    return next(iter(d["cameras"].values()))


def _first_ext(d: dict) -> list:
    if not d.get("extrinsics"):
        raise NotApplicable("rig has no extrinsics")
    return next(iter(d["extrinsics"].values()))


def _rig_wrong_version(ctx):
    return _edit_rig(ctx, lambda d: d.__setitem__("schema", "directfusion.rig/2"))


def _rig_nan(ctx):
    return _edit_rig(ctx, lambda d: _first_cam(d).__setitem__("fx", float("nan")))


def _rig_inf(ctx):
    def edit(d):
        _first_ext(d)[0][3] = float("inf")
    return _edit_rig(ctx, edit)


def _rig_non_rigid(ctx):
    def edit(d):
        m = _first_ext(d)
        for i in range(3):
            for j in range(3):
                m[i][j] = float(m[i][j]) * 1.2
    return _edit_rig(ctx, edit)


def _rig_unknown_field(ctx):
    return _edit_rig(ctx, lambda d: d.__setitem__("focal_lenght", 600))


def _rig_missing_field(ctx):
    return _edit_rig(ctx, lambda d: d.pop("depth_scale"))


def _rig_bad_camera_name(ctx):
    return _edit_rig(ctx, lambda d: d.__setitem__("color_camera", "rgb2"))


def _rig_size_mismatch(ctx):
    def edit(d):
        for c in d["cameras"].values():
            c["width"] = int(c["width"]) + 32
            c["cx"] = float(c["cx"]) + 16
    eff = _edit_rig(ctx, edit)
    # which of the two is wrong is ambiguous: naming an image of the capture is as good as the rig
    others = tuple(v for k, v in ctx.values.items() if PLACEHOLDER_KINDS.get(k) in ("capture", "tum", "recording"))
    return Effect(eff.names + others)


def _rig_huge_camera(ctx):
    def edit(d):
        for c in d["cameras"].values():
            c["width"] = c["height"] = 100000
            c["cx"] = c["cy"] = 50000.0
            c["fx"] = c["fy"] = 80000.0
    return _edit_rig(ctx, edit)


def _rig_scale_tiny(ctx):
    return _edit_rig(ctx, lambda d: d.__setitem__("depth_scale", 1e-300))


def _rig_focal_tiny(ctx):
    return _edit_rig(ctx, lambda d: _first_cam(d).__setitem__("fx", 1e-300))


def _rig_unknown_preset(ctx):
    ctx.values[ctx.target] = "tum-fr9"
    return Effect(("tum-fr9",))


# -- trajectory faults ---------------------------------------------------------------------------------
def _edit_traj(ctx, edit: Callable[[list[list[str]]], None]) -> Effect:
    f = ctx.path
    lines = f.read_text().splitlines()
    head = [ln for ln in lines if ln.startswith("#")]
    rows = [ln.split() for ln in lines if ln.strip() and not ln.startswith("#")]
    edit(rows)
    f.write_text("\n".join(head + [" ".join(r) for r in rows]) + "\n")
    return Effect((f.name, str(f)))


def _traj_nan(ctx):
    return _edit_traj(ctx, lambda rows: rows[3].__setitem__(1, "nan"))


def _traj_inf(ctx):
    return _edit_traj(ctx, lambda rows: rows[2].__setitem__(7, "inf"))


def _traj_unnormalised(ctx):
    def edit(rows):
        rows[2][4:8] = [f"{float(v) * 1.5:.9f}" for v in rows[2][4:8]]
    return _edit_traj(ctx, edit)


def _traj_nonmonotonic(ctx):
    def edit(rows):
        rows[2], rows[3] = rows[3], rows[2]
    return _edit_traj(ctx, edit)


def _traj_duplicate(ctx):
    return _edit_traj(ctx, lambda rows: rows[3].__setitem__(0, rows[2][0]))


def _traj_wrong_columns(ctx):
    return _edit_traj(ctx, lambda rows: rows[1].pop())


def _traj_empty(ctx):
    ctx.path.write_bytes(b"")
    return Effect((ctx.path.name, str(ctx.path)))


def _traj_binary(ctx):
    ctx.path.write_bytes(bytes(range(256)) * 4)
    return Effect((ctx.path.name, str(ctx.path)))


# -- recording faults ------------------------------------------------------------------------------------
def _rec_truncated(ctx):
    f = ctx.path
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    return Effect((f.name, str(f)))


def _rec_corrupt_middle(ctx):
    """4 KiB inverted in the middle, size unchanged. (A .db3 so damaged plays back 1 of 6 framesets
    through pyrealsense2 2.59 without any error: the reader must notice.)"""
    f = ctx.path
    b = bytearray(f.read_bytes())
    mid = len(b) // 2
    for k in range(mid, min(mid + 4096, len(b))):
        b[k] ^= 0xFF
    f.write_bytes(bytes(b))
    return Effect((f.name, str(f)))


def _rec_zero_byte(ctx):
    ctx.path.write_bytes(b"")
    return Effect((ctx.path.name, str(ctx.path)))


def _rec_not_a_recording(ctx):
    ctx.path.write_text("not a RealSense recording\n" * 50)
    return Effect((ctx.path.name, str(ctx.path)))


# -- board faults -----------------------------------------------------------------------------------------
def _board_not_boards(ctx):
    p = ctx.path
    if p.exists():
        shutil.rmtree(p)
    p.mkdir(parents=True)
    for i, src in enumerate(sorted((ctx.inputs.capture / "color").glob("*.png"))):
        shutil.copyfile(src, p / f"view{i:02d}.png")
    return Effect((str(p), p.name))


def _board_copies(ctx):
    """One view copied 12 times: before, exit 0 with a confident focal length 45 % off the truth."""
    p = ctx.path
    first = sorted(p.iterdir())[0]
    data = first.read_bytes()
    shutil.rmtree(p)
    p.mkdir(parents=True)
    for i in range(12):
        (p / f"view{i:02d}{first.suffix}").write_bytes(data)
    return Effect((str(p), p.name))


def _board_header_huge(ctx):
    p = ctx.path
    for f in sorted(p.iterdir()):
        f.write_bytes(png_claiming(60000, 60000, payload=100_000))
    return Effect((str(p), p.name))


def _board_empty(ctx):
    p = ctx.path
    if p.exists():
        shutil.rmtree(p)
    p.mkdir(parents=True)
    return Effect((str(p), p.name))


# -- output faults ------------------------------------------------------------------------------------------
def _primary_path(ctx) -> Path:
    if ctx.primary is None:
        raise NotApplicable("command has no input")
    return Path(ctx.values[ctx.primary])


def _out_inside_input(ctx):
    inp = _primary_path(ctx)
    if not inp.is_dir():
        raise NotApplicable("the command's input is a file")
    new = inp / ("result.json" if ctx.target == "out_file" else "out")
    ctx.values[ctx.target] = str(new)
    return Effect((str(new), str(inp), new.name))


def _out_is_input(ctx):
    inp = _primary_path(ctx)
    ctx.values[ctx.target] = str(inp)
    return Effect((str(inp), inp.name))


def _out_is_file(ctx):
    f = ctx.case_dir / "occupied.txt"
    f.write_text("a file the user already has\n")
    ctx.values[ctx.target] = str(f)
    return Effect((str(f), f.name))


def _out_file_is_folder(ctx):
    d = ctx.case_dir / f"a_folder{Path(ctx.values[ctx.target]).suffix}"
    d.mkdir()
    (d / "keep.txt").write_text("keep me\n")
    ctx.values[ctx.target] = str(d)
    return Effect((str(d), d.name))


def _out_parent_is_file(ctx):
    f = ctx.case_dir / "occupied.txt"
    f.write_text("a file the user already has\n")
    new = f / ("result" + Path(ctx.values[ctx.target]).suffix if ctx.target == "out_file" else "out")
    ctx.values[ctx.target] = str(new)
    return Effect((str(new), str(f), f.name))


def _out_readonly(ctx):
    parent = ctx.case_dir / "readonly"
    parent.mkdir()
    new = parent / Path(ctx.values[ctx.target]).name
    ctx.values[ctx.target] = str(new)
    return Effect((str(parent), new.name), Sandbox("readonly", parent))


def _disk_full(ctx):
    mount = ctx.case_dir / "smalldisk"
    mount.mkdir()
    new = mount / Path(ctx.values[ctx.target]).name
    ctx.values[ctx.target] = str(new)
    return Effect((str(mount), new.name), Sandbox("full", mount, free=0))  # any file written there


def _out_symlink_loop(ctx):
    loop = ctx.case_dir / "loop"
    os.symlink(loop, loop)
    new = loop / Path(ctx.values[ctx.target]).name if ctx.target == "out_file" else loop
    ctx.values[ctx.target] = str(new)
    return Effect((str(new), str(loop)))


def _out_name_too_long(ctx):
    new = ctx.case_dir / ("n" * 300 + Path(ctx.values[ctx.target]).suffix)
    ctx.values[ctx.target] = str(new)
    return Effect((str(new)[:200],))


def _write_enospc(ctx):
    base = ctx.case_dir / "disk"
    base.mkdir()
    new = base / Path(ctx.values[ctx.target]).name
    ctx.values[ctx.target] = str(new)
    return Effect((str(base), new.name), Sandbox("enospc", base, free=int(ctx.rng.integers(0, 1024))))


_NAMED_IMAGE = r"truncated|no IEND"
CAPTURES = ("capture", "tum")
FAULTS: list[Fault] = [
    # images of a capture (capture folder or TUM folder)
    Fault("png-truncated", CAPTURES, "colour PNG of frame 2 cut to half its bytes", _png_truncated,
          _NAMED_IMAGE, "frames", subprocess=True),
    Fault("png-zero-byte", CAPTURES, "depth PNG of frame 1 emptied (0 bytes)", _png_zero_byte,
          r"empty|0 bytes", "frames"),
    Fault("png-not-an-image", CAPTURES, "colour PNG of frame 3 replaced by text", _png_not_an_image,
          r"not a readable image|corrupt|not an image", "frames"),
    Fault("png-corrupt-data", CAPTURES, "32 bytes of compressed data inverted in frame 4's colour PNG (bit rot)",
          _png_corrupt_data, r"not a readable image|corrupt|CRC", "frames", subprocess=True),
    Fault("png-header-huge", CAPTURES, "colour PNG of frame 3: 1.1 MB whose header claims 20000x20000",
          _png_header_huge, r"20000x20000", "frames", subprocess=True),
    Fault("depth-8bit", CAPTURES, "depth PNG of frame 1 rewritten as 8-bit", _depth_8bit,
          r"8-bit.*16-bit|expected 16-bit", "frames"),
    Fault("color-16bit", CAPTURES, "colour PNG of frame 1 rewritten as 16-bit", _color_16bit,
          r"16-bit.*8-bit|expected 8-bit", "frames"),
    Fault("image-wrong-size", CAPTURES, "colour PNG of frame 2 at half size", _image_wrong_size,
          r"\d+x\d+, expected \d+x\d+|size", "frames"),
    Fault("color-depth-swapped", CAPTURES, "colour and depth columns of the index swapped", _color_depth_swapped,
          r"bit|swapped|channels|size", "frames"),
    # indexes
    Fault("index-missing-file", CAPTURES, "depth PNG of frame 3, named in the index, deleted", _index_missing_file,
          r"missing|not found"),
    Fault("index-path-escapes", "capture", "frames.txt names ../outside/000001.png", _index_path_escapes,
          r"relative|inside the folder"),
    Fault("timestamps-duplicate", CAPTURES, "frame 3 has frame 2's timestamp", _timestamps_duplicate,
          r"not after|increas"),
    Fault("timestamps-nonmonotonic", CAPTURES, "timestamps of frames 2 and 3 swapped", _timestamps_nonmonotonic,
          r"not after|increas"),
    Fault("index-garbage", CAPTURES, "a timestamp that is not a number", _index_garbage,
          r"not a number|bad index or timestamp"),
    Fault("frame-count-mismatch", "capture", "capture.yaml says 3 frames more than frames.txt lists",
          _frame_count_mismatch, r"frames"),
    Fault("capture-yaml-corrupt", "capture", "capture.yaml is not valid YAML", _capture_yaml_corrupt,
          r"cannot parse|not valid YAML"),
    Fault("capture-yaml-wrong-schema", "capture", "capture.yaml schema directfusion.capture/7",
          _capture_yaml_wrong_schema, r"schema"),
    Fault("capture-incomplete", "capture", "capture.yaml missing (an interrupted align)", _capture_incomplete,
          r"incomplete|capture\.yaml is missing|not a capture"),
    Fault("capture-interrupted", "capture", "a capture folder whose writer was killed after 3 frames",
          _capture_interrupted, r"incomplete|interrupted|capture\.yaml is missing"),
    Fault("capture-rig-invalid", "capture", "the capture's rig.yaml has a negative depth_scale", _capture_rig_corrupt,
          r"depth_scale"),
    Fault("folder-empty", CAPTURES, "the capture folder is empty", _folder_empty, r"empty|not a capture"),
    Fault("path-missing", CAPTURES, "the capture folder does not exist", _path_missing, r"not found|does not exist|no such"),
    Fault("tum-assoc-garbage", "tum", "associations.txt with a timestamp that is not a number", _tum_assoc_garbage,
          r"not a number"),
    # rigs
    Fault("rig-yaml-corrupt", "rig", "rig file is not valid YAML (unclosed brace)", _rig_yaml_corrupt,
          r"not valid YAML", subprocess=True),
    Fault("rig-wrong-version", "rig", "schema directfusion.rig/2", _rig_wrong_version, r"unsupported version|schema"),
    Fault("rig-nan", "rig", "fx of the first camera is NaN", _rig_nan, r"fx.*finite|NaN"),
    Fault("rig-inf", "rig", "an extrinsic translation is infinite", _rig_inf, r"finite|NaN or infinite"),
    Fault("rig-non-rigid", "rig", "an extrinsic rotation scaled by 1.2", _rig_non_rigid, r"not a rotation|rigid"),
    Fault("rig-unknown-field", "rig", "a misspelt top-level field", _rig_unknown_field, r"unknown field.*focal_lenght"),
    Fault("rig-missing-field", "rig", "depth_scale removed", _rig_missing_field, r"depth_scale: missing"),
    Fault("rig-bad-camera-name", "rig", "color_camera names a camera the rig does not have", _rig_bad_camera_name,
          r"rgb2.*not one of the cameras"),
    Fault("rig-size-mismatch", "rig", "every camera 32 px wider than the images", _rig_size_mismatch,
          r"\d+x\d+, expected \d+x\d+|size|match", "frames"),
    Fault("rig-huge-camera", "rig", "every camera 100000x100000 pixels", _rig_huge_camera,
          r"100000x100000", subprocess=True),
    Fault("rig-scale-tiny", "rig", "depth_scale 1e-300", _rig_scale_tiny, r"depth_scale.*outside"),
    Fault("rig-focal-tiny", "rig", "fx of the first camera 1e-300", _rig_focal_tiny, r"fx.*not a focal length"),
    Fault("rig-unknown-preset", "rig", "--rig tum-fr9", _rig_unknown_preset, r"unknown rig preset|not found"),
    # trajectories
    Fault("traj-nan", "trajectory", "a NaN translation", _traj_nan, r"NaN|infinite|finite"),
    Fault("traj-inf", "trajectory", "an infinite quaternion component", _traj_inf, r"NaN|infinite|finite"),
    Fault("traj-unnormalised-quaternion", "trajectory", "a quaternion of norm 1.5", _traj_unnormalised,
          r"quaternion norm|not 1|unit"),
    Fault("traj-nonmonotonic", "trajectory", "two poses out of order", _traj_nonmonotonic, r"not after|increas"),
    Fault("traj-duplicate-timestamps", "trajectory", "two poses with the same timestamp", _traj_duplicate,
          r"not after|increas|duplicate"),
    Fault("traj-wrong-columns", "trajectory", "a line with 7 values", _traj_wrong_columns, r"expected 8 values"),
    Fault("traj-empty", "trajectory", "an empty trajectory file", _traj_empty, r"no poses|empty"),
    Fault("traj-binary", "trajectory", "binary garbage instead of text", _traj_binary, r"cannot read|not a number|utf"),
    # recordings
    Fault("recording-truncated", "recording", "the recording cut to half its bytes", _rec_truncated,
          r"truncat|corrupt|incomplete|not a|cannot|invalid|unreadable|damaged", subprocess=True),
    Fault("recording-corrupt-middle", "recording", "4 KiB inverted in the middle of the recording (bit rot)",
          _rec_corrupt_middle, r"corrupt|malformed|damaged|truncat|incomplete|cannot|invalid|unreadable|expected",
          subprocess=True),
    Fault("recording-zero-byte", "recording", "a 0-byte recording", _rec_zero_byte,
          r"empty|0 bytes|truncat|corrupt|not a|cannot|invalid"),
    Fault("recording-not-a-recording", "recording", "a text file with the recording's name", _rec_not_a_recording,
          r"not a|corrupt|cannot|invalid|unreadable|unsupported"),
    # calibration boards
    Fault("board-not-boards", "board", "a folder of room pictures without any board", _board_not_boards,
          r"no (usable )?(\w+ )?board|board.*not found|not detected|too few"),
    Fault("board-copies", "board", "one view copied 12 times", _board_copies, r"repeat", "frames"),
    Fault("board-header-huge", "board", "every image's header claims 60000x60000", _board_header_huge,
          r"60000x60000", "frames", subprocess=True),
    Fault("board-empty", "board", "an empty image folder", _board_empty, r"empty|no image"),
    # outputs
    Fault("out-inside-input", "out_dir", "output folder inside the input folder", _out_inside_input,
          r"inside the input", "write"),
    Fault("out-file-inside-input", "out_file", "output file inside the input folder", _out_inside_input,
          r"inside the input", "write"),
    Fault("out-is-input", "out_dir", "output folder is the input itself", _out_is_input,
          r"inside the input|is the input|overwrite the input", "write"),
    Fault("out-file-is-input", "out_file", "output file is the input file itself", _out_is_input,
          r"overwrite the input|is the input|inside the input", "write"),
    Fault("out-is-file", "out_dir", "output folder path is an existing file", _out_is_file,
          r"not a folder|is a file|exists", "write"),
    Fault("out-file-is-folder", "out_file", "output file path is an existing folder", _out_file_is_folder,
          r"is a folder|directory", "write"),
    Fault("out-parent-is-file", "out_dir", "output folder below an existing file", _out_parent_is_file,
          r"not a directory|not a folder|cannot create", "write"),
    Fault("out-file-parent-is-file", "out_file", "output file below an existing file", _out_parent_is_file,
          r"not a directory|not a folder|cannot create", "write"),
    Fault("out-readonly", "out_dir", "output folder inside a read-only folder", _out_readonly,
          r"permission denied|read-only|not writable", "write", subprocess=True),
    Fault("out-file-readonly", "out_file", "output file inside a read-only folder", _out_readonly,
          r"permission denied|read-only|not writable", "write", subprocess=True),
    Fault("disk-full", "out_dir", "output folder on a full filesystem (tmpfs)", _disk_full,
          r"no space left on device", "write", subprocess=True, needs=("unshare",)),
    Fault("disk-full-file", "out_file", "output file on a full filesystem (tmpfs)", _disk_full,
          r"no space left on device", "write", subprocess=True, needs=("unshare",)),
    Fault("out-symlink-loop", ("out_dir", "out_file"), "output path through a symlink that points to itself",
          _out_symlink_loop, r"symlink loop", "write"),
    Fault("out-name-too-long", ("out_dir", "out_file"), "output name of 300 characters", _out_name_too_long,
          r"too long", "write"),
    Fault("write-enospc", "out_dir", "writes fail with ENOSPC after 0-1 KiB (injected in-process)", _write_enospc,
          r"no space left on device", "write"),
    Fault("write-enospc-file", "out_file", "writes fail with ENOSPC after 0-1 KiB (injected in-process)", _write_enospc,
          r"no space left on device", "write"),
]

_BY_NAME = {f.name: f for f in FAULTS}
assert len(_BY_NAME) == len(FAULTS), "fault names must be unique"


def fault_by_name(name: str) -> Fault:
    return _BY_NAME[name]
