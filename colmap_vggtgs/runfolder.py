"""The run folder: layout, the lock, refusal to clobber, resume checks, atomic completion.

Layout (see README "Run folder")::

    OUT/
      run.json            state of the run; "complete": true only once everything is written
      config.yaml         resolved settings
      run.log             full log
      keyframes.json      selected keyframes and windows (resume)
      submaps/NNN/        per-submap BA state (resume restarts from here)
      sparse/0/           COLMAP model             |
      gaussians.ply       merged 3DGS              |  written to OUT/.staging first,
      undistorted/        PINHOLE dataset          |  moved into place at the end
      trajectory.tum, keyframes.tum, calibration.json, report.html
      images/             links (or copies) of the input frames
      COMPLETE            written last
      .lock               held (flock) by the run writing into OUT

:func:`open_run` is the one way in: the caller has validated the input and the options
already (nothing is created for a request that fails there); it creates OUT, takes its lock
(a second run into the same folder is refused), refuses to clobber, checks a resumed run
against the saved one, and puts a replaced run (``--overwrite``) aside until the new one has
saved its first submap: a new run that fails before that leaves the folder as it found it.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Iterator, Optional

from .errors import ColmapVggtgsError, InputError
from .io.atomic import TMP_PREFIX, atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

COMPLETE = "COMPLETE"
RUN_JSON = "run.json"
LOCK = ".lock"
PREVIOUS_PREFIX = ".previous-run-"  # a run replaced by --overwrite, until the new one has a submap
# Everything a run may create; --overwrite removes exactly these, nothing else.
RUN_ENTRIES = ("run.json", "config.yaml", "run.log", "keyframes.json", "submaps", "sparse", "gaussians.ply",
               "gaussians_submaps", "undistorted", "trajectory.tum", "keyframes.tum", "calibration.json",
               "report.html", "metrics.json", "compare.json", "compare_colmap", "images", "COMPLETE",
               ".staging", "summary.json", "sfm")
# Settings that the saved keyframes (OUT/keyframes.json) and submaps (OUT/submaps/NNN) depend on:
# a resumed run must have them unchanged. The later stages (alignment, global BA, tracking,
# export) are recomputed on every resume, so their settings may change.
RESUME_SECTIONS = ("input", "keyframes", "windows", "frontend", "ba", "sfm")
RESUME_TOP_LEVEL = ("seed",)
# ... except these, which change where or how fast the work runs and not its result
RESUME_IGNORED = ("ba.processes", "frontend.overlap", "frontend.colmap_workers", "frontend.vggt_chunk")


def check_run_options(settings, *, workers: int = 1, ray_address: Optional[str] = None,
                      frontend_given: bool = False) -> None:
    """The options of a run that can be checked before anything is computed or written
    (InputError / WeightsError): the worker count, Ray when asked for, and the VGGT weights when
    the frontend needs them (found, not loaded: a damaged file is reported when it loads)."""
    import importlib.util

    if isinstance(workers, bool) or int(workers) != workers or int(workers) < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if (int(workers) > 1 or ray_address) and importlib.util.find_spec("ray") is None:
        raise InputError("--workers above 1 and --ray-address need Ray: pip install -e \".[distributed]\"")
    fs = settings.frontend
    if not frontend_given and fs.kind in ("auto", "vggt"):
        from .frontend.vggt.weights import resolve_weights  # light: no model is built

        if fs.kind == "vggt" or fs.vggt_weights is not None:
            if resolve_weights(fs.vggt_weights) is None:  # raises WeightsError for a bad path
                from .errors import WeightsError
                from .frontend import _weights_howto

                raise WeightsError(f"frontend 'vggt' was requested but no VGGT weights were found: "
                                   f"{_weights_howto()}")


class EarlyLog(logging.Handler):
    """The ``colmap_vggtgs`` log records of the checks made before OUT exists, to be written
    into ``OUT/run.log`` once it is open (:meth:`replay`). Use as a context manager."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []
        self._logger = logging.getLogger("colmap_vggtgs")
        self._level = self._logger.level
        self.seconds = 0.0

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def __enter__(self) -> "EarlyLog":
        self._t0 = time.perf_counter()
        self._logger.addHandler(self)
        if self._logger.level == logging.NOTSET or self._logger.level > logging.DEBUG:
            self._logger.setLevel(logging.DEBUG)
        return self

    def __exit__(self, *exc) -> None:
        self._logger.removeHandler(self)
        self._logger.setLevel(self._level)
        self.seconds = time.perf_counter() - self._t0

    def replay(self, handler: logging.Handler) -> None:
        for r in self.records:
            if r.levelno >= handler.level:
                handler.handle(r)


def is_run_folder(out: Path) -> bool:
    return (out / RUN_JSON).exists() or (out / COMPLETE).exists() or (out / "submaps").is_dir()


def _entries(out: Path) -> list[Path]:
    """What OUT holds besides its lock file."""
    return [p for p in out.iterdir() if p.name != LOCK] if out.is_dir() else []


def has_saved_submaps(out: Path) -> bool:
    """Whether ``OUT/submaps`` holds a finished submap (``NNN``; temporaries start with a dot)."""
    sub = Path(out) / "submaps"
    return sub.is_dir() and any(p.is_dir() and not p.name.startswith(".") for p in sub.iterdir())


def check_output_path(out: Path) -> None:
    """InputError unless OUT is, or can be created as, a folder (nothing is created here)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} exists and is not a folder; choose a folder")
    if out.exists():
        return
    for parent in out.absolute().parents:  # the nearest existing ancestor must be a writable folder
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise InputError(f"cannot create the output folder {out}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise InputError(f"cannot create the output folder {out}: {parent} is not writable")
            return


class RunLock:
    """An exclusive ``flock`` on ``OUT/.lock`` for as long as a run writes into OUT.

    The kernel releases it when the process ends, however it ends (a killed run leaves no
    stale lock). The file stays (removing it would let a third run lock a new file while a
    second one holds the old). Filesystems without locks (some network mounts) get a warning."""

    def __init__(self, out: Path) -> None:
        import fcntl

        self.path = Path(out) / LOCK
        self._fd: Optional[int] = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = ""
            try:
                holder = os.pread(self._fd, 200, 0).decode("utf-8", "replace").strip()
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None
            raise InputError(f"another colmap-vggtgs run{' (' + holder + ')' if holder else ''} is writing into "
                             f"{out}; wait for it to finish, or choose another output folder") from None
        except OSError as e:
            if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                os.close(self._fd)
                self._fd = None
                raise
            log.warning("cannot lock %s (%s): nothing stops another run from writing into %s meanwhile",
                        self.path, e.strerror, out)
        try:
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}".encode(), 0)
        except OSError:
            pass  # the note is for the message of a refused run only

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
            except OSError:
                pass
            os.close(self._fd)  # closing the last descriptor releases the flock
            self._fd = None


def remove_stale_temporaries(out: Path) -> list[str]:
    """Delete what interrupted writers left in OUT (``.tmp-*`` of the atomic writers, ``.staging``,
    ``submaps/.NNN.tmp-*`` and ``.NNN.old-*``). Only safe while holding the lock. Returns the names."""
    out = Path(out)
    gone = []
    for root, dirs, files in os.walk(out):
        here = Path(root)
        if here != out and here.name in ("images",) and here.parent in (out, out / "undistorted"):
            dirs[:] = []  # the frames themselves: nothing of the writers inside
        for name in list(dirs) + files:
            stale = name.startswith(TMP_PREFIX) or (here == out and name == ".staging") or (
                here == out / "submaps" and name.startswith(".") and (".tmp-" in name or ".old-" in name))
            if stale:
                p = here / name
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                gone.append(str(p.relative_to(out)))
                if name in dirs:
                    dirs.remove(name)
    if gone:
        log.info("removed %d temporary file(s) left by an interrupted run: %s", len(gone), ", ".join(gone[:5]))
    return gone


def _remove_entries(out: Path) -> None:
    for name in RUN_ENTRIES:
        p = out / name
        if p.is_symlink() or p.is_file():
            p.unlink()
        elif p.is_dir():
            shutil.rmtree(p)
    remove_stale_temporaries(out)


def _put_aside(out: Path) -> Path:
    """Move the run entries of OUT into ``OUT/.previous-run-XXXX`` (one rename each)."""
    aside = out / f"{PREVIOUS_PREFIX}{uuid.uuid4().hex[:8]}"
    aside.mkdir()
    for name in RUN_ENTRIES:
        p = out / name
        if p.exists() or p.is_symlink():
            os.replace(p, aside / name)
    remove_stale_temporaries(out)
    return aside


def _bring_back(out: Path, aside: Path) -> None:
    """Remove the new run's entries and move the previous run back from ``aside``."""
    _remove_entries(out)
    for p in aside.iterdir():
        os.replace(p, out / p.name)
    aside.rmdir()


def _settle_previous(out: Path) -> None:
    """A ``.previous-run-*`` left by a killed --overwrite run: back in place when the new run had
    saved no submap, else deleted (the new run is the one to resume)."""
    for aside in sorted(out.glob(PREVIOUS_PREFIX + "*")):
        if not aside.is_dir():
            continue
        if has_saved_submaps(out):
            shutil.rmtree(aside, ignore_errors=True)
            log.info("deleted %s: the run that replaced it had saved submaps", aside.name)
        else:
            _bring_back(out, aside)
            log.info("restored the previous run of %s: the run that was to replace it was interrupted "
                     "before its first submap", out)


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix.rstrip("."): d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _settings_changes(out: Path, settings_dict: dict[str, Any]) -> tuple[list[str], list[str]]:
    """(changes of settings the saved state depends on, other changes), each ``"key old -> new"``,
    against ``OUT/config.yaml``."""
    import yaml

    try:
        saved = yaml.safe_load((out / "config.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return [], []
    old, new = _flat(saved), _flat(settings_dict)
    binding, other = [], []
    for key in sorted(set(old) & set(new)):
        a, b = old[key], new[key]
        if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
            a, b = list(a or []), list(b or [])
        if a == b or key in RESUME_IGNORED:
            continue
        text = f"{key} {old[key]!r} -> {new[key]!r}"
        section = key.split(".", 1)[0]
        (binding if section in RESUME_SECTIONS or key in RESUME_TOP_LEVEL else other).append(text)
    return binding, other


def _check_resume(out: Path, state: dict[str, Any], input_path: Path, fingerprint: Optional[dict],
                  settings_dict: Optional[dict]) -> None:
    """Refuse a resume whose input or settings do not match the saved keyframes and submaps
    (InputError naming what changed); log the settings of the recomputed stages that changed."""
    saved_work = (out / "keyframes.json").is_file() or has_saved_submaps(out)
    prev_fp = state.get("input_fingerprint")
    prev = state.get("input")
    if prev_fp and fingerprint:
        if prev_fp.get("digest") != fingerprint.get("digest"):
            if saved_work:
                n0, n1 = prev_fp.get("num_frames"), fingerprint.get("num_frames")
                what = (f"{n0} frames then, {n1} now" if n0 != n1 else
                        f"{n1} frames then and now, but other files, sizes or timestamps")
                raise InputError(f"--resume: the input is not the one the run in {out} started from ({what}): "
                                 "its saved keyframes and submaps would not match; resume with the same "
                                 "input, or start over with --overwrite")
            log.info("--resume: the input changed, but nothing was saved yet: starting over")
        elif prev and Path(prev).resolve() != Path(input_path).resolve():
            log.info("--resume: the same frames as before, now at %s (were at %s)", input_path, prev)
    elif prev and Path(prev).resolve() != Path(input_path).resolve():
        raise InputError(f"--resume: {out} was made from {prev}, not {input_path}; "
                         "use another output folder or --overwrite")
    if settings_dict is None:
        return
    binding, other = _settings_changes(out, settings_dict)
    if binding and saved_work:
        more = f" (and {len(binding) - 3} more)" if len(binding) > 3 else ""
        raise InputError(f"--resume: the run in {out} was made with other settings for its saved keyframes "
                         f"and submaps: {'; '.join(binding[:3])}{more}; resume with the saved settings "
                         f"(--config {out / 'config.yaml'}), or start over with --overwrite")
    if binding or other:
        log.info("--resume: %s recomputed with the changed settings: %s",
                 "everything is" if binding else "the alignment, tracking and export are",
                 "; ".join(binding + other))


def _failed_on_input(exc: BaseException) -> bool:
    """An error of the request (bad input, options, weights, a full disk): exit code 2."""
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    return isinstance(exc, ColmapVggtgsError) and getattr(exc, "exit_code", 1) == 2


@contextlib.contextmanager
def open_run(out: Path, input_path: Path, *, overwrite: bool, resume: bool, fingerprint: Optional[dict] = None,
             settings_dict: Optional[dict] = None) -> Iterator[dict[str, Any]]:
    """Create or reopen OUT for one run and hold its lock while the block runs; yields the
    previous ``run.json`` state when resuming (else ``{}``).

    Call it once the input and the options are validated. ``fingerprint``: the input's
    (:meth:`~colmap_vggtgs.io.FrameSource.fingerprint`), kept in ``run.json``; ``settings_dict``:
    the run's resolved settings (``Settings.to_dict()``). Refuses (InputError, before touching
    anything in OUT) a folder that holds other files, an existing run without ``overwrite`` or
    ``resume``, a run another process holds, and a resume whose input or keyframe/submap
    settings changed. ``overwrite`` puts the existing run aside: it is deleted once the new run
    has saved a submap (or ends without error), and put back if the new run fails before that.
    A new run that fails on its input (an error with exit code 2) before its first submap
    removes what it wrote (and OUT, if it created it).
    """
    out = Path(out)
    check_output_path(out)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder {out}: {e.strerror}") from e
    try:
        lock = RunLock(out)
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    aside: Optional[Path] = None
    fresh = True
    try:
        _settle_previous(out)
        state: dict[str, Any] = {}
        if _entries(out):
            if not is_run_folder(out):
                if overwrite:
                    raise InputError(f"{out} is not empty and holds no colmap-vggtgs run; "
                                     "refusing to overwrite it (choose an empty or new folder)")
                if resume:
                    raise InputError(f"--resume: {out} holds no colmap-vggtgs run to resume")
                raise InputError(f"output folder {out} already holds other files; choose an empty or new folder")
            if resume:
                state = load_json(out / RUN_JSON) or {}
                _check_resume(out, state, input_path, fingerprint, settings_dict)
                fresh = False
                if (out / COMPLETE).exists():
                    log.info("the run in %s was complete; re-exporting from its saved state", out)
                    (out / COMPLETE).unlink()
            elif overwrite:
                aside = _put_aside(out)
                log.info("--overwrite: the run in %s is put aside (in %s) until this one has saved a submap",
                         out, aside.name)
            else:
                raise InputError(f"output folder {out} already holds a colmap-vggtgs run; "
                                 "pass --overwrite to replace it or --resume to continue it")
        elif resume:
            log.info("--resume: %s holds no run yet; starting a new one", out)
        remove_stale_temporaries(out)
        if fingerprint is not None:
            update_state(out, input=str(Path(input_path).resolve()), input_fingerprint=fingerprint)
    except BaseException:
        lock.release()
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    try:
        yield state
    except BaseException as e:
        saved = has_saved_submaps(out)
        if aside is not None and not saved:
            _bring_back(out, aside)
            log.info("the previous run in %s is kept: this run failed before its first submap", out)
        elif aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
        elif fresh and not saved and _failed_on_input(e):
            _remove_entries(out)
            lock.release()
            if created and not _entries(out):
                shutil.rmtree(out, ignore_errors=True)
        raise
    else:
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
    finally:
        lock.release()


def write_config(out: Path, settings_yaml: str) -> None:
    """``OUT/config.yaml``: the resolved settings of the run."""
    atomic_write_text(Path(out) / "config.yaml", settings_yaml)


def load_json(path: Path) -> Optional[Any]:
    """The JSON content of ``path``, or None when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def load_keyframes(out: Path, num_frames: int) -> Optional[dict[str, Any]]:
    """``OUT/keyframes.json`` (``keyframes``, ``windows``) when it was written for ``num_frames`` frames."""
    state = load_json(Path(out) / "keyframes.json")
    if not state or state.get("num_frames") != num_frames:
        return None
    return state


def write_keyframes(out: Path, num_frames: int, keyframes: list[int], windows: list[list[int]]) -> None:
    """``OUT/keyframes.json``: the selected keyframes and windows, for ``--resume``."""
    atomic_write_json(Path(out) / "keyframes.json", {"num_frames": num_frames, "keyframes": keyframes,
                                                     "windows": windows})


def every_submap_saved(out: Path, num_frames: int) -> bool:
    """Whether every window of ``OUT/keyframes.json`` has its ``OUT/submaps/NNN`` (a resumed
    run with no bundle adjustment left to run: a re-export)."""
    state = load_keyframes(out, num_frames)
    if state is None:
        return False
    return all((Path(out) / "submaps" / f"{wi:03d}").is_dir() for wi in range(len(state.get("windows", []))))


def update_state(out: Path, **fields: Any) -> dict[str, Any]:
    p = Path(out) / RUN_JSON
    try:
        state = json.loads(p.read_text())
    except (OSError, ValueError):
        state = {}
    state.update(fields)
    state["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic_write_json(p, state)
    return state


def mark_complete(out: Path) -> None:
    update_state(out, complete=True, stage="complete")
    atomic_write_text(Path(out) / COMPLETE, time.strftime("%Y-%m-%dT%H:%M:%S\n"))
