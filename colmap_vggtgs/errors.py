"""One exception hierarchy for the whole package.

The CLI maps every :class:`ColmapVggtgsError` to a single line on stderr and a
non-zero exit code; the library itself only raises and logs.
"""


class ColmapVggtgsError(Exception):
    """Base class of every error this package raises on purpose."""

    exit_code = 1


class InputError(ColmapVggtgsError):
    """The user's input (images, video, options, output folder) cannot be used."""

    exit_code = 2


class ConfigError(InputError):
    """Settings are invalid (bad value, unknown key, unreadable YAML)."""


class FrontendError(ColmapVggtgsError):
    """A prior provider (VGGT or COLMAP) could not produce a prior for a window."""


class WeightsError(FrontendError):
    """Network weights are missing or cannot be loaded."""

    exit_code = 2


class OptimizationError(ColmapVggtgsError):
    """An optimisation diverged or had nothing to optimise."""


class AlignmentError(ColmapVggtgsError):
    """Submaps could not be aligned (no overlap, degenerate geometry)."""


class ExportError(ColmapVggtgsError):
    """Writing the outputs failed (disk full, unwritable folder)."""

    exit_code = 2


class EvaluationError(ColmapVggtgsError):
    """Evaluation inputs are missing or do not match."""

    exit_code = 2
