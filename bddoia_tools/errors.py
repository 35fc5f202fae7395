"""Named errors. The CLI turns every :class:`BddoiaError` into ``Error: ...`` and exit 1.

A message says what is wrong, where (file, record, JSON path) and how to fix it.
"""

from __future__ import annotations


class BddoiaError(Exception):
    """Base class of every error the toolkit reports to a user (exit 1, no traceback)."""


class AnnotationError(BddoiaError):
    """An annotation file is unreadable, not JSON, or has the wrong top-level shape."""


class LayoutError(BddoiaError):
    """The dataset folder does not hold BDD-OIA files where they are looked for."""


class LabelMapError(BddoiaError):
    """A label-map file is unreadable or inconsistent with the 25-label index order."""


class OutputExistsError(BddoiaError):
    """An output exists and ``--force`` was not given."""


class ManifestError(BddoiaError):
    """A manifest or splits table is missing, empty or has the wrong columns."""


class CheckpointError(BddoiaError):
    """A checkpoint is unreadable, unsafe, or made for another label map or model config."""


class ConfigError(BddoiaError):
    """A config file or option is invalid (unknown key, wrong type, bad value)."""


class LockError(BddoiaError):
    """Another run holds the output folder."""
