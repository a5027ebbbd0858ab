"""`stereotrack calibrate intrinsics` and `stereotrack calibrate pair` (step 1 of the procedure)."""

from __future__ import annotations

import sys
from pathlib import Path

from vision.errors import InputError


def register(sub, group) -> None:
    cal = group("calibrate", "the four-step calibration procedure and its checks")
    p = cal.add_parser(
        "intrinsics",
        help="intrinsic calibration of one camera from images of a chessboard or ChArUco board",
        description="Detect the board in every image, calibrate with OpenCV "
        "(calibrateCameraExtended), write the camera YAML and a report picture (residual "
        "vectors, coverage, tilts) and print RMS, K, distortion with standard deviations and "
        "capture guidance.",
    )
    p.add_argument("--images", required=True, metavar="GLOB", help="image files, e.g. 'data/left*.jpg' (quote it)")
    p.add_argument("--board", required=True, metavar="SPEC",
                   help="chessboard:COLSxROWS:SQUARE_M (inner corners) or charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares)")
    p.add_argument("--model", choices=("standard", "rational"), default="standard",
                   help="distortion model: standard = k1 k2 p1 p2 k3, rational = + k4 k5 k6 (default standard)")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic",
                   help="chessboard corners: classic = findChessboardCorners + cornerSubPix (default), "
                   "sb = findChessboardCornersSB")
    p.add_argument("--out", metavar="CAMERA.yaml", help="write the camera model (K, dist, image_size) here")
    p.add_argument("--report", metavar="PICTURE.png", help="write the report picture here")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run_intrinsics)

    q = cal.add_parser(
        "pair",
        help="camera-pair check: stereo calibration of two calibrated cameras on shared board views",
        description="Detect the board in matching left/right images (paired by sorted order), run "
        "cv2.stereoCalibrate with both intrinsics fixed and report RMS, baseline and epipolar error.",
    )
    q.add_argument("--left", required=True, metavar="GLOB")
    q.add_argument("--right", required=True, metavar="GLOB")
    q.add_argument("--board", required=True, metavar="SPEC")
    q.add_argument("--left-camera", metavar="CAMERA.yaml", help="left intrinsics (default: calibrate from --left)")
    q.add_argument("--right-camera", metavar="CAMERA.yaml", help="right intrinsics (default: calibrate from --right)")
    q.add_argument("--model", choices=("standard", "rational"), default="standard")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=run_pair)


def _load_camera(path: str):
    from vision.camera import CameraModel

    p = Path(path)
    if not p.is_file():
        raise InputError(f"camera file '{path}' does not exist")
    try:
        return CameraModel.from_yaml(p.read_text(), where=str(path))
    except InputError:
        raise
    except Exception as exc:  # YAML syntax errors and the like
        raise InputError(f"camera file '{path}': {exc}") from None


def run_intrinsics(args) -> int:
    from calibration.guidance import guidance_from_result
    from calibration.intrinsics import calibrate_intrinsics
    from stereotrack.cli import print_json
    from vision.calib_boards import parse_board_spec

    board = parse_board_spec(args.board)
    result = calibrate_intrinsics(args.images, board, model=args.model, progress=not args.json,
                                  detector=args.detector)
    guidance = guidance_from_result(result)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(result.camera.to_yaml())
    if args.report:
        from calibration.report import write_intrinsics_report

        write_intrinsics_report(result, args.report, guidance)
    summary = result.summary()
    summary["guidance"] = guidance.to_dict()
    summary["camera_file"] = args.out
    summary["report"] = args.report
    if args.json:
        print_json(summary)
        return 0
    K, s = result.camera.K, result.std_intrinsics
    print(f"views used {len(result.views_used)}, rejected {len(result.views_rejected)}; "
          f"RMS reprojection error {result.rms_px:.4f} px ({args.model} model)")
    print(f"fx {K[0, 0]:.3f} +- {s['fx']:.3f}  fy {K[1, 1]:.3f} +- {s['fy']:.3f}  "
          f"cx {K[0, 2]:.3f} +- {s['cx']:.3f}  cy {K[1, 2]:.3f} +- {s['cy']:.3f} px")
    names = [n for n in s if n not in ("fx", "fy", "cx", "cy")]
    print("dist " + "  ".join(f"{n} {v:.6g} +- {s[n]:.2g}" for n, v in zip(names, result.camera.dist, strict=True)))
    for path, e in zip(result.views_used, result.per_view_rms_px, strict=True):
        print(f"  {path}: {e:.3f} px")
    for r in result.views_rejected:
        print(f"  {r.path}: rejected ({r.reason})")
    print(f"guidance: {'GOOD ENOUGH' if guidance.good_enough else 'not yet good enough'}")
    for line in guidance.advice:
        print(f"  - {line}")
    if args.out:
        print(f"camera model written to {args.out}")
    if args.report:
        print(f"report picture written to {args.report}")
    sys.stdout.flush()
    return 0


def run_pair(args) -> int:
    from calibration.intrinsics import calibrate_intrinsics, camera_pair_check
    from stereotrack.cli import print_json
    from vision.calib_boards import parse_board_spec

    board = parse_board_spec(args.board)
    cams = []
    for cam_file, images in ((args.left_camera, args.left), (args.right_camera, args.right)):
        if cam_file:
            cams.append(_load_camera(cam_file))
        else:
            cams.append(calibrate_intrinsics(images, board, model=args.model, progress=not args.json).camera)
    check = camera_pair_check(args.left, args.right, board, cams[0], cams[1], progress=not args.json)
    summary = check.summary()
    summary["K_left"], summary["K_right"] = cams[0].K, cams[1].K
    if args.json:
        print_json(summary)
        return 0
    print(f"pairs used {len(check.views_used)}, rejected {len(check.views_rejected)}")
    print(f"stereo RMS {check.rms_px:.4f} px (intrinsics fixed), epipolar RMS {check.epipolar_rms_px:.4f} px")
    print(f"baseline {check.baseline_m:.5f} m; left camera centre in right frame "
          f"{check.T_right_left[:3, 3].round(5).tolist()} m")
    for r in check.views_rejected:
        print(f"  {r.path}: rejected ({r.reason})")
    return 0
