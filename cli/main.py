"""The ``colmap-vggtgs`` command.

Thin by design: parse arguments, build settings, call the library, and turn
known errors into one line on stderr with a non-zero exit code. Heavy modules
are imported inside the command functions so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import errno
import logging
import signal
import sys
from pathlib import Path
from typing import Optional, Sequence, get_args

# light (dataclasses and the error classes): --help stays instant
from colmap_vggtgs.config import (DeviceName, ExportCameraModel, InputKind, PresetName, Settings, UserFrontendKind,
                                   parse_set_items)
from colmap_vggtgs.errors import ColmapVggtgsError, InputError

from . import nvs as _nvs

log = logging.getLogger("colmap_vggtgs")


def _add_settings_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("settings")
    g.add_argument("--preset", choices=get_args(PresetName), default=None,
                   help="named settings preset (default: default; accurate: default plus a global bundle "
                        "adjustment of the keyframes, with the other frames interpolated between them, "
                        "minutes slower on a long sequence; paper: the paper's "
                        "hyper-parameters, 640 px working size, slower)")
    g.add_argument("--config", type=Path, help="YAML file of setting overrides, e.g. 'ba: {iterations: 300}'")
    g.add_argument("--device", choices=get_args(DeviceName), default=None,
                   help="where to compute (auto: CUDA when available, with CPU-appropriate settings otherwise)")
    g.add_argument("--max-size", type=int, help="longest side of the working resolution in pixels (0: input size)")
    g.add_argument("--seed", type=int, help="random seed")
    g.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one setting, e.g. --set ba.iterations=300 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="colmap-vggtgs",
        description="Uncalibrated VGGT-GS SLAM for the COLMAP toolchain: photos or a video in, "
                    "a COLMAP sparse model with OPENCV calibration plus 3D Gaussian Splatting PLYs out.",
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("reconstruct", help="reconstruct a folder of images, a TUM sequence or a video",
                       description="Run VGGT-GS SLAM on IMAGES (folder, TUM folder with rgb.txt, or video file) "
                                   "and write a COLMAP model, 3DGS PLY and reports into OUT.")
    r.add_argument("images", type=Path, help="image folder, TUM sequence folder, or video file")
    r.add_argument("out", type=Path, help="output run folder")
    r.add_argument("--overwrite", action="store_true", help="replace an existing run in OUT")
    r.add_argument("--resume", action="store_true", help="continue an interrupted run in OUT")
    r.add_argument("--input-kind", choices=get_args(InputKind),
                   help="photos: one SfM registers every image; video: keyframes and submaps chained in time; "
                        "auto (default): from capture times, the number of images and their motion")
    r.add_argument("--frontend", choices=get_args(UserFrontendKind), help="prior provider (default auto)")
    r.add_argument("--vggt-weights", type=Path, help="VGGT-1B checkpoint (model.pt or model.safetensors)")
    r.add_argument("--camera-model", choices=get_args(ExportCameraModel),
                   help="exported COLMAP camera model (OPENCV: gsplat/nerfstudio; FULL_OPENCV keeps k3)")
    r.add_argument("--per-submap-cameras", action="store_true", help="one COLMAP camera per submap")
    r.add_argument("--text", action="store_true", help="also write the COLMAP model as text")
    r.add_argument("--copy-images", action="store_true", help="copy frames into OUT/images instead of linking")
    r.add_argument("--video-fps", type=float, help="decode a video at this frame rate")
    r.add_argument("--stride", type=int, help="keep every n-th frame")
    r.add_argument("--max-frames", type=int, help="use at most this many frames")
    r.add_argument("--allow-mixed-sizes", action="store_true",
                   help="resize frames whose size differs from the first frame's instead of failing")
    r.add_argument("--no-undistorted", action="store_true", help="skip OUT/undistorted")
    r.add_argument("--sh-degree", type=int, choices=(0, 1, 2, 3),
                   help="spherical-harmonics degree the bundle adjustment fits (default 0: view-independent "
                        "colour); OUT/gaussians.ply always has degree 3, zeros above the fitted degree")
    r.add_argument("--workers", type=int, default=1, help="parallel submap workers (Ray; 1: in process)")
    r.add_argument("--ray-address", help="address of an existing Ray cluster")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    r.add_argument("-v", "--verbose", action="store_true", help="debug logging on the console")
    _add_settings_args(r)

    e = sub.add_parser("evaluate", help="ATE/RPE and calibration error against ground truth",
                       description="Evaluate OUT/trajectory.tum (and the exported calibration) against ground truth.")
    e.add_argument("out", type=Path, help="run folder written by reconstruct")
    e.add_argument("--gt", type=Path, required=True, help="ground-truth trajectory in TUM format (camera-to-world)")
    e.add_argument("--gt-calib", type=Path, help='ground-truth calibration JSON {"model","width","height","params","convention"}')
    e.add_argument("--gt-timestamps", choices=["stamp", "index"], default="stamp",
                   help="associate by nearest timestamp within 20 ms (stamp) or by frame index")
    e.add_argument("--align", choices=["sim3", "se3"], default="sim3", help="trajectory alignment (default sim3)")
    e.add_argument("--delta", type=int, default=1, help="RPE frame delta")

    c = sub.add_parser("compare", help="compare the run against COLMAP's own SfM on the same frames",
                       description="Run pycolmap SfM on the same frames and compare calibration and poses.")
    c.add_argument("out", type=Path, help="run folder written by reconstruct")
    c.add_argument("--colmap", action="store_true", required=True, help="compare against pycolmap SfM")
    c.add_argument("--images", type=Path, help="input frames (default: the run's input)")
    c.add_argument("--gt", type=Path, help="ground-truth trajectory (TUM) to score both")
    c.add_argument("--gt-calib", type=Path, help="ground-truth calibration JSON to score both")
    c.add_argument("--gt-timestamps", choices=["stamp", "index"], default="stamp")
    _nvs.add_parser(sub)
    return p


def _settings_from_args(args):
    s = Settings.from_preset(args.preset or "default")
    config_keys: set = set()
    if args.config is not None:
        s = Settings.from_yaml(args.config, base=s if args.preset else None)
        config_keys = _yaml_keys(args.config)
    ov: dict = {}

    def put(section: Optional[str], key: str, value) -> None:
        if value is None:
            return
        (ov.setdefault(section, {}) if section else ov)[key] = value

    put(None, "device", args.device)
    put(None, "seed", args.seed)
    put("input", "max_size", args.max_size)
    if args.command == "reconstruct":
        put("input", "kind", args.input_kind)
        put("input", "video_fps", args.video_fps)
        put("input", "stride", args.stride)
        put("input", "max_frames", args.max_frames)
        if args.allow_mixed_sizes:
            put("input", "allow_mixed_sizes", True)
        put("frontend", "kind", args.frontend)
        put("frontend", "vggt_weights", str(args.vggt_weights) if args.vggt_weights else None)
        put("export", "camera_model", args.camera_model)
        if args.text:
            put("export", "text", True)
        if args.copy_images:
            put("export", "copy_images", True)
        if args.per_submap_cameras:
            put("export", "per_submap_cameras", True)
        if args.no_undistorted:
            put("export", "undistorted", False)
        put("ba", "sh_degree", args.sh_degree)
    for section, values in parse_set_items(args.set).items():
        ov.setdefault(section, {}).update(values)
    user_keys = {(sec, k) for sec, v in ov.items() if isinstance(v, dict) for k in v} | config_keys
    return s.merged(ov), user_keys


def _yaml_keys(path) -> set:
    """(section, key) pairs a --config file sets (they count as the user's, like --set)."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return set()  # Settings.from_yaml has already reported a broken file
    return {(sec, k) for sec, v in data.items() if isinstance(v, dict) for k in v} if isinstance(data, dict) else set()


def _setup_console_logging(verbose: bool) -> None:
    root = logging.getLogger("colmap_vggtgs")
    root.setLevel(logging.DEBUG)
    for h in list(root.handlers):
        if getattr(h, "_colmap_vggtgs_console", False):
            root.removeHandler(h)

    class _Below(logging.Filter):
        def filter(self, record):
            return record.levelno < logging.WARNING

    out = logging.StreamHandler(sys.stdout)
    out.setLevel(logging.DEBUG if verbose else logging.INFO)
    out.addFilter(_Below())
    out.setFormatter(logging.Formatter("%(message)s"))
    err = logging.StreamHandler(sys.stderr)
    err.setLevel(logging.WARNING)
    err.setFormatter(logging.Formatter("warning: %(message)s"))
    for h in (out, err):
        h._colmap_vggtgs_console = True  # type: ignore[attr-defined]
        root.addHandler(h)
    root.propagate = False


class Terminated(KeyboardInterrupt):
    """SIGTERM (``timeout``, ``docker stop``, systemd), handled as Ctrl-C is."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


def _handle_sigterm() -> None:
    """SIGTERM ends a command the way Ctrl-C does (one line, exit 143, no native stack trace).

    Called after the native libraries are imported: importing pycolmap (through pyceres) installs
    glog's failure handler for SIGTERM, which prints a native stack trace and kills the process."""
    import pycolmap  # noqa: F401  (its import is what replaces the handler)

    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # main() called from a thread other than the main one: signals are not ours
        pass


def _cmd_reconstruct(args) -> int:
    settings, user_keys = _settings_from_args(args)
    if args.overwrite and args.resume:
        raise InputError("--overwrite and --resume exclude each other: choose one")
    _handle_sigterm()
    from colmap_vggtgs.exporters.report import format_summary_table
    from colmap_vggtgs.pipeline import reconstruct

    result = reconstruct(args.images, args.out, settings, overwrite=args.overwrite, resume=args.resume,
                         progress=not args.quiet, user_keys=user_keys, workers=args.workers,
                         ray_address=args.ray_address)
    print(format_summary_table(result.summary))
    return 0


def _cmd_evaluate(args) -> int:
    from colmap_vggtgs.eval.evaluate import evaluate

    evaluate(args.out, args.gt, gt_calib=args.gt_calib, gt_timestamps=args.gt_timestamps,
             delta=args.delta, align=args.align)
    return 0


def _cmd_compare(args) -> int:
    _handle_sigterm()
    from colmap_vggtgs.eval.compare import compare_with_colmap

    compare_with_colmap(args.out, images_dir=args.images, gt=args.gt, gt_calib=args.gt_calib,
                        gt_timestamps=args.gt_timestamps)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from colmap_vggtgs import __version__

        print(f"colmap-vggtgs {__version__}")
        return 0
    if not args.command:
        parser.print_help()
        return 2
    _setup_console_logging(getattr(args, "verbose", False))
    previous = signal.getsignal(signal.SIGTERM)
    try:
        return {"reconstruct": _cmd_reconstruct, "evaluate": _cmd_evaluate, "compare": _cmd_compare,
                "nvs": _nvs.run}[args.command](args)
    except ColmapVggtgsError as e:
        print(f"error: {_one_line(str(e))}", file=sys.stderr)
        return e.exit_code
    except BrokenPipeError:  # the output went into a pipe that closed (| head): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt as e:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM while this one is reported
        how = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
        again = "; rerun with --resume to continue" if args.command == "reconstruct" else ""
        print(f"error: {how}{again}", file=sys.stderr)
        return 143 if isinstance(e, Terminated) else 130
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            print(f"error: no space left on the device while writing {e.filename or 'the outputs'}; "
                  "free some space and rerun with --resume", file=sys.stderr)
            return 2
        if e.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
            print(f"error: cannot write {e.filename}: {e.strerror}", file=sys.stderr)
            return 2
        if e.errno in (errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG):
            print(f"error: {e.strerror}: {e.filename}", file=sys.stderr)
            return 2
        raise
    finally:
        if signal.getsignal(signal.SIGTERM) is not previous:  # a library caller's handler comes back
            try:
                signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
            except ValueError:
                pass


def _one_line(msg: str) -> str:
    return " ".join(msg.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
