"""Point-cloud libraries (Open3D, small_gicp) against numpy/scipy code, on the same data.

    .venv/bin/pip install --target /tmp/pclibs open3d-cpu small_gicp   # not into .venv
    apt-get install libusb-1.0-0                                        # Open3D loads it
    python benchmarks/bench_pointcloud.py --extra-path /tmp/pclibs
    python benchmarks/bench_pointcloud.py --extra-path /tmp/pclibs --objects 10 --queries 3

The numpy/scipy side is the reference implementation in `_icp_reference.py` (`voxel_downsample`,
`pca_normals`, `reference_cloud`, `icp_point_to_plane`): the numpy/scipy implementation the
project used for +icp until it was replaced by rgbd (`perception.estimators.rgbd`).

Unseen procedural objects (test seeds, one family after another), each seen in 5 rendered
RGB-D reference views; the fused cloud is each view's depth inside its eroded mask in the
object frame, and the reference cloud is that cloud voxel-downsampled (voxel = box diagonal
/ --voxel-divisor) with PCA normals. Queries are the object alone at a random pose
(`render_query`, 256 x 256), their depth back-projected inside the mask eroded by 2 px and
thinned to at most 3,000 points (as +icp did). Every library gets the same arrays; each
operation is timed on one thread (OMP, BLAS and each library's own thread count set to 1;
small_gicp also with 2 threads) and checked against numpy/scipy:

- voxel: downsampling the fused cloud (point counts; Open3D anchors its grid half a voxel
  lower, numpy and small_gicp at the origin);
- normals: k = 12 normals of the reference cloud (angle to numpy's PCA normals);
- knn build, knn k=1, knn k=12: the reference cloud's KD-tree, the query points (at the true
  pose) against it, and the cloud against itself (same squared distances as cKDTree);
- icp: point-to-plane ICP of each query from a start perturbed from the truth (--rot-deg,
  --trans-m), numpy `icp_point_to_plane` (shrinking gate from --max-corr) against Open3D
  `registration_icp` point-to-plane and small_gicp `align` PLANE_ICP and GICP (fixed gate
  --max-corr; '2-pass': then again with --fine-corr, as numpy's gate shrinks; the per-query
  source preparation is timed with it): ADD(S) against the ground truth (its median, 90th
  percentile and share under 0.1 d), the median rotation error (objects not flagged
  symmetric) and translation error;
- batch nn: a hypothesis search's lookups, --hypotheses random rotations x --hyp-points
  query points stacked, --hyp-iterations times, against one model cloud (voxel = diagonal /
  40, clipped to 2-10 mm): the nearest model point of each (same distance as cKDTree).

A library that cannot be imported is skipped with a printed note. Prints median ms per call,
the speed-up over numpy/scipy (ratio of medians, and the median of per-call ratios against
numpy's call on the same item, which drifting machine load disturbs less) and the accuracy;
writes benchmarks/results/pointcloud.json.
"""

from __future__ import annotations

import os

# One thread for every library: set before numpy, scipy, Open3D or small_gicp load.
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import importlib
import itertools
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _cli import BadArgument, Parser, at_least, user_errors, write_result
from _icp_reference import (
    K_NORMALS,
    icp_point_to_plane,
    pca_normals,
    reference_cloud,
    voxel_downsample,
)
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geometry import invert
from perception.metrics import add, add_or_adds, adds, diameter, rotation_error_deg
from perception.references import render_query, render_references
from perception.registration import backproject
from scenes.procedural import FAMILIES, TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer

RESULTS = Path(__file__).parent / "results"
LIBRARIES = ("open3d", "small_gicp")
NP = "numpy/scipy"
MAX_QUERY_POINTS = 3000  # as +icp thinned the query depth
# small_gicp's default stop (0.1 degree, 1 mm) ends before numpy's (step < 1e-6): tighter.
SG_EPS = {"rotation_epsilon": 1e-4, "translation_epsilon": 1e-5}


def _finite_pair(name: str, values: list[float], low: float, high: float) -> tuple[float, float]:
    lo, hi = values
    if not (math.isfinite(lo) and math.isfinite(hi)) or not low <= lo <= hi <= high:
        raise BadArgument(f"--{name} must be two numbers {low} <= LO <= HI <= {high}, got {values}")
    return lo, hi


def load_libraries(names: list[str], extra: list[Path]) -> dict[str, Any]:
    """The importable ones of `names`, after appending `extra` to sys.path (after the venv's
    own packages, so its numpy is the one loaded); a note for each that is not."""
    for path in extra:
        if not path.is_dir():
            raise BadArgument(f"--extra-path {path} is not a folder")
        sys.path.append(str(path))
    found = {}
    for name in names:
        try:
            found[name] = importlib.import_module(name)
        except ImportError as exc:
            print(f"note: {name} not benchmarked: cannot import it ({exc})")
    return found


def fused_cloud(views) -> np.ndarray:
    """Object-frame points [N, 3] of every view's depth inside its eroded mask, as
    `reference_cloud` downsamples them."""
    pts = []
    for v in views:
        inner = cv2.erode(v.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        T = invert(v.T_cam_obj)
        pts.append(backproject(v.depth, v.K, inner) @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts)


def query_points(view) -> np.ndarray:
    """Camera-frame points of the query depth inside the mask eroded by 2 px, thinned."""
    mask = cv2.erode(view.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    src = backproject(view.depth, view.K, mask)
    if len(src) > MAX_QUERY_POINTS:
        src = src[:: len(src) // MAX_QUERY_POINTS + 1]
    return src


def perturbed(T: np.ndarray, centre: np.ndarray, rng, rot_deg, trans_m) -> np.ndarray:
    """T_cam_obj turned by a random rotation of rot_deg (uniform in the range) about the box
    centre and shifted by trans_m (uniform) in a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR = Rotation.from_rotvec(np.radians(rng.uniform(*rot_deg)) * axis).as_matrix()
    shift = rng.normal(size=3)
    shift *= rng.uniform(*trans_m) / np.linalg.norm(shift)
    c_cam = T[:3, :3] @ centre + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = dR @ T[:3, :3]
    out[:3, 3] = c_cam + shift - out[:3, :3] @ centre
    return out


def pose_errors(T_gt, T, pts, d, sym) -> dict[str, float]:
    """Rotation (degrees) and translation (mm) error, ADD(S) (mm) and whether it is < 0.1 d,
    and whether plain ADD (no symmetry forgiven) is."""
    e_add = float(add(pts, T_gt, T))
    e = float(add_or_adds(e_add, adds(pts, T_gt, T), sym))
    return {
        # A symmetric object's spin is not observable: no rotation error for it (NaN).
        "rot_deg": math.nan if sym else float(rotation_error_deg(T_gt[:3, :3], T[:3, :3])),
        "trans_mm": 1e3 * float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3])),
        "adds_mm": 1e3 * e,
        "ok": float(e < 0.1 * d),
        "add_ok": float(e_add < 0.1 * d),
    }


class Bench:
    """Times and accuracy of each (operation, library), filled item by item."""

    def __init__(self, repeats: int) -> None:
        self.repeats = repeats
        self.ms: dict[tuple[str, str], list[float]] = {}
        self.acc: dict[tuple[str, str], dict[str, list[float]]] = {}
        self.keys: dict[tuple[str, str], None] = {}  # (operation, library) in first-seen order

    def time(self, op: str, lib: str, fn: Callable[[], Any], repeats: int | None = None) -> Any:
        out = None
        for _ in range(repeats or self.repeats):
            t = time.perf_counter()
            out = fn()
            self.keys[(op, lib)] = None
            self.ms.setdefault((op, lib), []).append(1e3 * (time.perf_counter() - t))
        return out

    def note(self, op: str, lib: str, **values: float) -> None:
        self.keys[(op, lib)] = None
        row = self.acc.setdefault((op, lib), {})
        for k, v in values.items():
            row.setdefault(k, []).append(float(v))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit normals a and b [N, 3], sign ignored (zero normals: 90)."""
    cos = np.abs((a * b).sum(axis=1)) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12
    )
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def _same_sq(d_ref: np.ndarray, d: np.ndarray, scale: float) -> float:
    """Share of rows whose squared distances match the reference within 1e-9 of scale^2."""
    d_ref, d = d_ref.reshape(len(d_ref), -1), np.asarray(d, np.float64).reshape(len(d_ref), -1)
    return float(np.all(np.abs(d_ref - d) <= 1e-9 * scale**2, axis=1).mean())


def _o3d_knn(o3d, nns, pts: np.ndarray, k: int) -> np.ndarray:
    """Squared distances [M, k] of Open3D's (tensor) KD-tree search, as numpy."""
    return nns.knn_search(o3d.core.Tensor(pts), k)[1].numpy()


def bench_object(b: Bench, libs: dict[str, Any], k: int, family: str, s: int, args) -> None:
    o3d, sg = libs.get("open3d"), libs.get("small_gicp")
    asset = make_object(family, s)
    rng = np.random.default_rng([args.seed, k])
    views = render_references(asset, 5, rng)
    diag = float(np.linalg.norm(asset.extents))
    voxel = max(diag / args.voxel_divisor, 1e-4)
    raw = fused_cloud(views)
    with ObjectViewRenderer(asset, 256, 256) as r:
        queries = [render_query(r, asset, rng) for _ in range(args.queries)]

    # Voxel downsampling of the fused cloud (registration time).
    n_np = len(b.time("voxel", NP, lambda: voxel_downsample(raw, voxel)))
    b.note("voxel", NP, points=n_np, ratio=1.0)
    if o3d is not None:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raw))
        n = len(b.time("voxel", "open3d", lambda: pc.voxel_down_sample(voxel)).points)
        b.note("voxel", "open3d", points=n, ratio=n / n_np)
    if sg is not None:
        for t, lab in ((1, "small_gicp"), (2, "small_gicp x2")):
            n = b.time("voxel", lab, lambda t=t: sg.voxelgrid_sampling(raw, voxel, t)).size()
            b.note("voxel", lab, points=n, ratio=n / n_np)

    # Normals of the reference cloud (the same points for all).
    cloud = reference_cloud(raw, voxel)
    model = cloud["points"].astype(np.float64)
    normals = b.time("normals", NP, lambda: pca_normals(model, K_NORMALS))
    b.note("normals", NP, median_deg=0.0, p99_deg=0.0)
    if o3d is not None:

        def o3d_normals():
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(K_NORMALS))
            return np.asarray(pc.normals)

        ang = _angle_deg(normals, b.time("normals", "open3d", o3d_normals))
        b.note("normals", "open3d", median_deg=np.median(ang), p99_deg=np.percentile(ang, 99))
    if sg is not None:
        for t, lab in ((1, "small_gicp"), (2, "small_gicp x2")):

            def sg_normals(t=t):
                pc = sg.PointCloud(model)
                sg.estimate_normals(pc, num_neighbors=K_NORMALS, num_threads=t)
                return pc.normals()[:, :3]

            ang = _angle_deg(normals, b.time("normals", lab, sg_normals))
            b.note("normals", lab, median_deg=np.median(ang), p99_deg=np.percentile(ang, 99))

    # KD-trees: build, query points at the true pose (k = 1), the cloud itself (k = 12).
    q_obj = np.concatenate(
        [
            query_points(q) @ invert(q.T_cam_obj)[:3, :3].T + invert(q.T_cam_obj)[:3, 3]
            for q in queries
        ]
    )
    tree = b.time("knn build", NP, lambda: cKDTree(model))
    d1 = b.time("knn k=1", NP, lambda: tree.query(q_obj, k=1))[0] ** 2
    d12 = b.time("knn k=12", NP, lambda: tree.query(model, k=K_NORMALS))[0] ** 2
    for op in ("knn k=1", "knn k=12"):
        b.note(op, NP, same=1.0)
    if o3d is not None:

        def o3d_build():
            nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(model))
            nns.knn_index()
            return nns

        nns = b.time("knn build", "open3d", o3d_build)
        for op, pts, kk, ref in (("knn k=1", q_obj, 1, d1), ("knn k=12", model, K_NORMALS, d12)):
            dd = b.time(op, "open3d", lambda pts=pts, kk=kk: _o3d_knn(o3d, nns, pts, kk))
            b.note(op, "open3d", same=_same_sq(ref, dd, diag))
    if sg is not None:
        for t, lab in ((1, "small_gicp"), (2, "small_gicp x2")):
            st = b.time("knn build", lab, lambda t=t: sg.KdTree(model, t))
            for op, pts, kk, ref in (
                ("knn k=1", q_obj, 1, d1),
                ("knn k=12", model, K_NORMALS, d12),
            ):
                dd = b.time(
                    op, lab, lambda st=st, pts=pts, kk=kk, t=t: st.batch_knn_search(pts, kk, t)[1]
                )
                b.note(op, lab, same=_same_sq(ref, dd, diag))

    # Point-to-plane ICP from perturbed starts (model side prepared once, untimed).
    pts, d, sym = asset.model_points, diameter(asset.model_points), asset.symmetric
    centre = 0.5 * (asset.box_min + asset.box_max)
    normals_ref = cloud["normals"].astype(np.float64)
    if o3d is not None:
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
        target.normals = o3d.utility.Vector3dVector(normals_ref)
        o3d_reg = o3d.pipelines.registration
        crit = o3d_reg.ICPConvergenceCriteria(1e-6, 1e-6, args.icp_iterations)
    if sg is not None:
        sg_tree = sg.KdTree(model)
        sg_plane = sg.PointCloud(model)
        sg.estimate_normals(sg_plane, sg_tree, K_NORMALS)
        sg_cov = sg.PointCloud(model)
        sg.estimate_covariances(sg_cov, sg_tree, K_NORMALS)
    g1, g2 = (args.max_corr,), (args.max_corr, args.fine_corr)
    sg_runs = [  # (kind, threads, gates, label)
        ("PLANE_ICP", 1, g1, "small_gicp PLANE_ICP"),
        ("PLANE_ICP", 2, g1, "small_gicp PLANE_ICP x2"),
        ("PLANE_ICP", 1, g2, "small_gicp PLANE_ICP 2-pass"),
        ("GICP", 1, g1, "small_gicp GICP"),
        ("GICP", 2, g1, "small_gicp GICP x2"),
        ("GICP", 1, g2, "small_gicp GICP 2-pass"),
    ]
    for q in queries:
        src = query_points(q)
        T0 = perturbed(q.T_cam_obj, centre, rng, args.rot_deg, args.trans_m)
        b.note("icp", "start", **pose_errors(q.T_cam_obj, T0, pts, d, sym))
        T = b.time(
            "icp",
            NP,
            lambda src=src, T0=T0: icp_point_to_plane(
                src,
                model,
                normals_ref,
                T0,
                iterations=args.icp_iterations,
                max_dist_m=args.max_corr,
                tree=tree,
            )[0],
        )
        b.note("icp", NP, **pose_errors(q.T_cam_obj, T, pts, d, sym))
        if o3d is not None:
            for gates, lab in ((g1, "open3d"), (g2, "open3d 2-pass")):

                def o3d_icp(src=src, T0=T0, gates=gates):
                    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
                    est = o3d_reg.TransformationEstimationPointToPlane()
                    T = invert(T0)
                    for gate in gates:
                        T = o3d_reg.registration_icp(source, target, gate, T, est, crit)
                        T = np.asarray(T.transformation)
                    return invert(T)

                T = b.time("icp", lab, o3d_icp)
                b.note("icp", lab, **pose_errors(q.T_cam_obj, T, pts, d, sym))
        if sg is not None:
            for kind, t, gates, lab in sg_runs:

                def sg_icp(src=src, T0=T0, kind=kind, t=t, gates=gates):
                    source = sg.PointCloud(src)
                    if kind == "GICP":
                        sg.estimate_covariances(source, num_neighbors=K_NORMALS, num_threads=t)
                    T = invert(T0)
                    for gate in gates:
                        T = sg.align(
                            sg_cov if kind == "GICP" else sg_plane,
                            source,
                            sg_tree,
                            init_T_target_source=T,
                            registration_type=kind,
                            max_correspondence_distance=gate,
                            num_threads=t,
                            max_iterations=args.icp_iterations,
                            **SG_EPS,
                        ).T_target_source
                    return invert(T)

                T = b.time("icp", lab, sg_icp)
                b.note("icp", lab, **pose_errors(q.T_cam_obj, T, pts, d, sym))

    # The batched lookups of a hypothesis search: H rotations x P points, a few iterations.
    h_voxel = float(np.clip(diag / 40.0, 0.002, 0.01))
    h_model = voxel_downsample(raw, h_voxel)
    h_tree = cKDTree(h_model)
    src = query_points(queries[0])
    src = src[rng.choice(len(src), min(args.hyp_points, len(src)), replace=False)]
    src_c = src - src.mean(axis=0)
    R = Rotation.random(args.hypotheses, random_state=rng).as_matrix()
    stacks = []
    for _ in range(args.hyp_iterations):  # each step moves every hypothesis a little
        R = Rotation.from_rotvec(rng.normal(0, np.radians(2.0), (len(R), 3))).as_matrix() @ R
        p = np.einsum("hij,nj->hni", R, src_c) + h_model.mean(axis=0)
        stacks.append(p.reshape(-1, 3) + rng.normal(0, 0.002, 3))
    bound = d / 4.0
    h_o3d = h_sg = None
    if o3d is not None:
        h_o3d = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(h_model))
        h_o3d.knn_index()
    if sg is not None:
        h_sg = sg.KdTree(h_model)
    for p in stacks:
        ref = b.time("batch nn", NP, lambda p=p: h_tree.query(p, k=1), 1)[0] ** 2
        b.note("batch nn", NP, same=1.0, points=len(p))
        dd = b.time("batch nn", "scipy workers=2", lambda p=p: h_tree.query(p, workers=2), 1)[0]
        b.note("batch nn", "scipy workers=2", same=_same_sq(ref, dd**2, diag))
        lab = "scipy bounded d/4"
        dd = b.time("batch nn", lab, lambda p=p: h_tree.query(p, distance_upper_bound=bound), 1)[0]
        inside = ref < bound**2
        b.note("batch nn", lab, same=_same_sq(ref[inside], dd[inside] ** 2, diag))
        if h_o3d is not None:
            dd = b.time("batch nn", "open3d", lambda p=p: _o3d_knn(o3d, h_o3d, p, 1), 1)
            b.note("batch nn", "open3d", same=_same_sq(ref, dd, diag))
        if h_sg is not None:
            for t, lab in ((1, "small_gicp"), (2, "small_gicp x2")):
                dd = b.time("batch nn", lab, lambda p=p, t=t: h_sg.batch_knn_search(p, 1, t)[1], 1)
                b.note("batch nn", lab, same=_same_sq(ref, dd, diag))


def _icp_text(a: dict[str, list[float]]) -> str:
    rot = _nan_none(np.nanmedian, a["rot_deg"])
    rot_text = "-" if rot is None else f"{rot:.2f}"
    return (
        f"ADD(S) {np.median(a['adds_mm']):.2f} mm (p90 {np.percentile(a['adds_mm'], 90):.1f}),"
        f" <0.1d {100 * np.mean(a['ok']):.0f} % (ADD {100 * np.mean(a['add_ok']):.0f} %);"
        f" rot {rot_text} deg, trans"
        f" {np.median(a['trans_mm']):.2f} mm"
    )


ACCURACY = {
    "voxel": lambda a: f"{np.median(a['points']):.0f} points, x{np.median(a['ratio']):.3f}",
    "normals": lambda a: (
        f"angle median {np.median(a['median_deg']):.2g} p99 {np.max(a['p99_deg']):.2g} deg"
    ),
    "knn build": lambda a: "",
    "knn k=1": lambda a: f"same distances {100 * np.mean(a['same']):.1f} %",
    "knn k=12": lambda a: f"same distances {100 * np.mean(a['same']):.1f} %",
    "icp": lambda a: _icp_text(a),
    "batch nn": lambda a: f"same distances {100 * np.mean(a['same']):.1f} %",
}


def _nan_none(fn: Callable, values: list[float]) -> float | None:
    """fn (a NaN-skipping statistic) of values; None where every value is NaN."""
    finite = [v for v in values if not math.isnan(v)]
    return float(fn(finite)) if finite else None


def summarise(b: Bench) -> tuple[list[dict], dict]:
    rows, out = [], {}
    for op, lib in sorted(b.keys, key=lambda key: list(ACCURACY).index(key[0])):
        ms = b.ms.get((op, lib))
        base = b.ms.get((op, NP))
        acc = b.acc.get((op, lib), {})
        row = {
            "operation": op,
            "library": lib,
            "median_ms": float(np.median(ms)) if ms else None,
            "p90_ms": float(np.percentile(ms, 90)) if ms else None,
            "n_calls": len(ms) if ms else 0,
            "speedup_vs_numpy": float(np.median(base) / np.median(ms)) if ms and base else None,
            # Per call against numpy's call on the same item just before: robust to load drift.
            "paired_speedup": (
                float(np.median(np.divide(base, ms)))
                if ms and base and len(ms) == len(base)
                else None
            ),
            "accuracy_median": {k: _nan_none(np.nanmedian, v) for k, v in acc.items()},
            "accuracy_mean": {k: _nan_none(np.nanmean, v) for k, v in acc.items()},
            "accuracy_values": {
                k: [None if math.isnan(x) else x for x in v] for k, v in acc.items()
            },
            "accuracy_text": ACCURACY[op](acc) if acc else "",
        }
        rows.append(row)
        out.setdefault(op, {})[lib] = row
    return rows, out


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--queries", type=int, default=3, help="queries per object")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per item (not batch nn)")
    p.add_argument("--voxel-divisor", type=float, default=100.0, help="voxel = diagonal / this")
    p.add_argument("--rot-deg", type=float, nargs=2, default=[5.0, 15.0], metavar=("LO", "HI"))
    p.add_argument("--trans-m", type=float, nargs=2, default=[0.01, 0.02], metavar=("LO", "HI"))
    p.add_argument("--icp-iterations", type=int, default=30)
    p.add_argument("--max-corr", type=float, default=0.02, help="ICP pair gate, metres")
    p.add_argument(
        "--fine-corr",
        type=float,
        default=0.004,
        help="the libraries' '2-pass' rows: a second ICP from the first's pose with this gate",
    )
    p.add_argument("--hypotheses", type=int, default=500)
    p.add_argument("--hyp-points", type=int, default=300)
    p.add_argument("--hyp-iterations", type=int, default=7)
    p.add_argument("--libraries", default=",".join(LIBRARIES))
    p.add_argument(
        "--extra-path",
        type=Path,
        action="append",
        default=[],
        help="a folder to import the libraries from (appended to sys.path; repeatable)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS / "pointcloud.json")
    args = p.parse_args(argv)
    at_least(1, objects=args.objects, queries=args.queries, repeats=args.repeats)
    at_least(1, icp_iterations=args.icp_iterations, hypotheses=args.hypotheses)
    at_least(10, hyp_points=args.hyp_points)
    at_least(1, hyp_iterations=args.hyp_iterations)
    at_least(0, seed=args.seed)
    if args.objects > len(TEST_SEEDS):
        raise BadArgument(f"--objects must be <= {len(TEST_SEEDS)}, got {args.objects}")
    if not (math.isfinite(args.voxel_divisor) and 5.0 <= args.voxel_divisor <= 1000.0):
        raise BadArgument(f"--voxel-divisor must be in [5, 1000], got {args.voxel_divisor}")
    for name, gate in (("max-corr", args.max_corr), ("fine-corr", args.fine_corr)):
        if not (math.isfinite(gate) and 0.001 <= gate <= 0.5):
            raise BadArgument(f"--{name} must be in [0.001, 0.5] metres, got {gate}")
    args.rot_deg = _finite_pair("rot-deg", args.rot_deg, 0.0, 90.0)
    args.trans_m = _finite_pair("trans-m", args.trans_m, 0.0, 0.2)
    names = [n.strip() for n in args.libraries.split(",") if n.strip()]
    unknown = sorted(set(names) - set(LIBRARIES))
    if unknown:
        raise BadArgument(f"--libraries: unknown {unknown}; choose from {list(LIBRARIES)}")
    libs = load_libraries(names, args.extra_path)
    b = Bench(args.repeats)
    pairs = zip(itertools.cycle(FAMILIES), TEST_SEEDS[: args.objects], strict=False)
    t0 = time.perf_counter()
    for k, (family, s) in enumerate(pairs):
        bench_object(b, libs, k, family, s, args)
        print(f"object {k + 1}/{args.objects} ({family}) done, {time.perf_counter() - t0:.0f} s")
    rows, by_op = summarise(b)
    print(
        f"\n{'operation':<10}{'library':<28}{'median ms':>10}{'p90 ms':>9}{'vs numpy':>9}"
        f"{'paired':>8}  accuracy"
    )
    for r in rows:
        ms = (
            f"{r['median_ms']:>10.3f}{r['p90_ms']:>9.3f}"
            if r["median_ms"] is not None
            else " " * 19
        )
        sp = f"{r['speedup_vs_numpy']:>8.2f}x" if r["speedup_vs_numpy"] else " " * 9
        sp += f"{r['paired_speedup']:>7.2f}x" if r["paired_speedup"] else " " * 8
        print(f"{r['operation']:<10}{r['library']:<28}{ms}{sp}  {r['accuracy_text']}")
    result = {
        "command": "python benchmarks/bench_pointcloud.py " + " ".join(argv or sys.argv[1:]),
        "load_average": list(os.getloadavg()),
        "threads": "1 (OMP, BLAS, each library); 'x2' and 'workers=2' rows: 2",
        "libraries": {
            n: {"version": getattr(m, "__version__", None), "file": getattr(m, "__file__", None)}
            for n, m in libs.items()
        },
        "settings": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in vars(args).items()
            if k not in ("extra_path", "out")
        },
        "operations": by_op,
    }
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
