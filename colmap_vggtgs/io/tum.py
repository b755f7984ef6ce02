"""TUM RGB-D formats: trajectories (``t tx ty tz qx qy qz qw``) and ``rgb.txt``.

Trajectory files hold camera-to-world poses (``world_from_cam``) of the camera's
optical centre, quaternions in xyzw order, as read by evo (``evo_ape tum``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..geometry import rotmat_to_quat_wxyz

# The factory calibration of the TUM RGB-D Freiburg 1 colour camera (the dataset's
# "calibrated" intrinsics, fr1/*), 640x480, OpenCV pixel convention.
TUM_FR1_FACTORY = Camera(640, 480, 517.3, 516.5, 318.6, 255.3, k1=0.2624, k2=-0.9531, k3=1.1633,
                         p1=-0.0054, p2=0.0026)


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    """[..., 4] (x, y, z, w), any norm -> [..., 3, 3] rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 4] unit quaternions (x, y, z, w) with w >= 0."""
    q = rotmat_to_quat_wxyz(np.asarray(R, dtype=np.float64))
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _read_text(path: Path) -> str:
    """The UTF-8 text of ``path``; InputError for a file that is not text or cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"{path} is not a text file (no UTF-8 at byte {e.start}); "
                         "expected lines 'timestamp ...'") from None
    except OSError as e:
        raise InputError(f"cannot read {path}: {e.strerror}") from e


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory.

    Returns ``(timestamps [N] float64, world_from_cam [N, 4, 4] float64)``.
    Lines starting with ``#`` and blank lines are skipped; values may be separated
    by spaces, tabs or commas. Raises :class:`InputError` for a missing file or a
    malformed line (naming the line).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"trajectory file {path} does not exist")
    rows = []
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise InputError(f"{path}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', got {line!r}") from None
        if len(vals) != 8:
            raise InputError(f"{path}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', found {len(vals)}")
        if not np.all(np.isfinite(vals)) or np.linalg.norm(vals[4:]) < 1e-12:
            raise InputError(f"{path}:{lineno}: non-finite value or zero quaternion")
        rows.append(vals)
    if not rows:
        raise InputError(f"trajectory file {path} holds no poses")
    a = np.asarray(rows, dtype=np.float64)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_rotmat(a[:, 4:8])
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T


def write_tum(path, timestamps, world_from_cam) -> Path:
    """Write camera-to-world poses [N, 4, 4] with timestamps [N] as a TUM trajectory."""
    path = Path(path)
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    if len(ts) != len(T):
        raise ValueError(f"{len(ts)} timestamps for {len(T)} poses")
    q = rotmat_to_quat_xyzw(T[:, :3, :3])
    lines = [f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}"
             for t, p, qq in zip(ts, T[:, :3, 3], q)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# timestamp tx ty tz qx qy qz qw (camera-to-world)\n" + "\n".join(lines) + "\n")
    return path


def read_rgb_txt(path) -> list[tuple[float, str]]:
    """Read a TUM ``rgb.txt``: ``[(timestamp, relative path), ...]`` in file order."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist")
    out = []
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise InputError(f"{path}:{lineno}: expected 'timestamp filename', got {line!r}")
        try:
            t = float(parts[0])
        except ValueError:
            raise InputError(f"{path}:{lineno}: timestamp {parts[0]!r} is not a number") from None
        out.append((t, parts[1]))
    if not out:
        raise InputError(f"{path} lists no images")
    return out
