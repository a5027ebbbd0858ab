"""The general-purpose alternative of the rail bench: pycolmap (COLMAP's CPU SIFT, matching,
incremental SfM and triangulation) on the same images as our known-pose pipeline.

Two routes, both timed from the images in memory to an evaluated cloud:

* ``sfm``: blind SfM (``incremental_mapping``) with the calibrated intrinsics fixed, then a
  similarity from the reconstructed camera centres to the nominal CNC/arch centres (what a
  user of the bench would do to get metres and the bench frame), then the same ICP + two-way
  evaluation as ours;
* ``known``: the nominal poses given to COLMAP, ``triangulate_points`` only (no pose
  estimation).

Every COLMAP option is its default except: the calibrated intrinsics are given and kept fixed
(ours uses them as known too), ``num_threads`` = 2 (the machine's cores) and the pairing.
Matching is COLMAP's sequential matcher over the station-major image order, ``overlap`` = 14
images ahead: every camera of the same and the next two stations (1-2 cm along-rail baselines;
exhaustive matching of 217 images would be 23,436 pairs). COLMAP's CPU SIFT upsamples the
first octave (``first_octave`` = -1): on a 1600 x 1200 image that is ~5 s of one core and
13-16k features; ``first_octave`` = 0 would be ~3.5x faster (measured on two images). COLMAP's dense
stage (PatchMatch) needs CUDA, so on this CPU machine its cloud is the sparse one: the
comparison states that (GT-EX, the completeness, is poor by construction).

pycolmap is an optional extra (``pip install stereotrack[colmap]``); :func:`available` tells.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def available() -> str | None:
    """None when pycolmap can be imported, else the reason it cannot."""
    try:
        import pycolmap  # noqa: F401
    except ImportError as exc:
        return f"pycolmap is not installed ({exc}); pip install 'stereotrack[colmap]'"
    return None


def _write_images(images: np.ndarray, folder: Path) -> list[str]:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(images.shape[0]):
        for j in range(images.shape[1]):
            name = f"s{i:02d}_c{j}.png"
            cv2.imwrite(str(folder / name), images[i, j], [cv2.IMWRITE_PNG_COMPRESSION, 1])
            names.append(name)
    return names


def _camera_params(camera) -> str:
    K, d = camera.K, np.ravel(camera.dist)
    # COLMAP's OPENCV model: fx, fy, cx, cy, k1, k2, p1, p2 (k3 must be 0 to be exact).
    return ",".join(f"{v:.10g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2], d[0], d[1], d[2], d[3]))


def _points(rec) -> np.ndarray:
    pts = [p.xyz for p in rec.points3D.values()]
    return np.array(pts, dtype=float).reshape(-1, 3)


def run(images: np.ndarray, T_world_cam: np.ndarray, camera, routes=("known", "sfm"), overlap: int = 14,
        max_features: int = 8192, num_threads: int = 2, workdir: str | None = None, report=None) -> dict:
    """Run the requested pycolmap routes; per route the seconds of each stage and the cloud.

    ``T_world_cam`` (n_stations, n_cameras, 4, 4): the nominal poses (``known`` uses them as
    COLMAP's poses, ``sfm`` only to put its cloud in metres in the bench frame). ``report(dict)``
    is called after every stage with the figures so far (a long run leaves them behind)."""
    import pycolmap

    tmp = tempfile.TemporaryDirectory(dir=workdir)
    root = Path(tmp.name)
    out: dict = {"pycolmap_version": pycolmap.__version__, "overlap": overlap, "max_features": max_features,
                 "num_threads": num_threads, "image_size": list(images.shape[2:4][::-1])}
    t0 = time.perf_counter()
    names = _write_images(images, root / "images")
    out["write_images_s"] = time.perf_counter() - t0
    db = root / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    reader.camera_params = _camera_params(camera)
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = max_features
    ext.num_threads = num_threads
    out["sift_options"] = str(ext.sift)
    t0 = time.perf_counter()
    pycolmap.extract_features(db, root / "images", image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    out["extract_s"] = time.perf_counter() - t0
    report and report(out)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    pairing.quadratic_overlap = False
    pairing.num_threads = num_threads
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    t0 = time.perf_counter()
    pycolmap.match_sequential(db, pairing_options=pairing, matching_options=matching, device=pycolmap.Device.cpu)
    out["match_s"] = time.perf_counter() - t0
    with pycolmap.Database.open(db) as d:
        out["image_pairs_matched"], out["image_pairs_verified"] = d.num_matched_image_pairs(), d.num_verified_image_pairs()
    report and report(out)
    poses = {n: T_world_cam[i, j] for n, (i, j) in zip(names, np.ndindex(*T_world_cam.shape[:2]), strict=True)}
    if "known" in routes:
        t0 = time.perf_counter()
        rec = _known_pose_reconstruction(db, poses)
        (root / "known").mkdir()
        rec = pycolmap.triangulate_points(rec, db, root / "images", root / "known", options=_pipeline_options(num_threads))
        out["known"] = {"triangulate_s": time.perf_counter() - t0, "points_m": _points(rec),
                        "registered_images": rec.num_reg_images()}
        report and report(out)
    if "sfm" in routes:
        t0 = time.perf_counter()
        (root / "sfm").mkdir()
        maps = pycolmap.incremental_mapping(db, root / "images", root / "sfm", options=_pipeline_options(num_threads))
        t_map = time.perf_counter() - t0
        r = {"mapping_s": t_map, "models": len(maps)}
        if maps:
            rec = max(maps.values(), key=lambda m: m.num_reg_images())
            r["registered_images"] = rec.num_reg_images()
            r["points_m"], r["sim3_rms_m"] = _to_bench_frame(rec, poses)
        else:
            r["points_m"], r["registered_images"] = np.zeros((0, 3)), 0
        out["sfm"] = r
    tmp.cleanup()
    return out


def _pipeline_options(num_threads: int):
    """COLMAP's incremental pipeline defaults, except: the calibrated intrinsics stay fixed
    (ours uses them as known too) and ``num_threads`` threads."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    opts.num_threads = num_threads
    opts.mapper.num_threads = num_threads
    return opts


def _known_pose_reconstruction(db_path: Path, poses: dict):
    import pycolmap

    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db_path) as db:
        for cam in db.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        for img in db.read_all_images():
            T_cam_world = np.linalg.inv(poses[img.name])
            im = pycolmap.Image(name=img.name, camera_id=img.camera_id, image_id=img.image_id)
            im.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in db.read_keypoints(img.image_id)[:, :2]])
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(T_cam_world[:3, :4]))
    return rec


def _to_bench_frame(rec, poses: dict) -> tuple[np.ndarray, float]:
    """SfM cloud mapped by the least-squares similarity (Umeyama) from the reconstructed camera
    centres to the nominal ones; also the RMS of the centres after the fit [m]."""
    src, dst = [], []
    for im in rec.images.values():
        if im.has_pose and im.name in poses:
            src.append(im.projection_center())
            dst.append(poses[im.name][:3, 3])
    src, dst = np.array(src), np.array(dst)
    if len(src) < 3:
        return np.zeros((0, 3)), float("nan")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    A, B = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(B.T @ A / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (A**2).sum(1).mean()
    t = mu_d - s * R @ mu_s
    rms = float(np.sqrt(np.mean(np.sum((s * src @ R.T + t - dst) ** 2, 1))))
    return s * _points(rec) @ R.T + t, rms
