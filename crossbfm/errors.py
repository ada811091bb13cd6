"""One exception tree for the whole toolkit.

Every message names what was bad, where it was found (file, line, clip, frame, robot) and,
where there is a closed set, the valid choices. The CLI maps each class to an exit code.
"""

from __future__ import annotations


class CrossBFMError(Exception):
    """Base of every error the toolkit raises on purpose."""

    exit_code = 1


class ConfigError(CrossBFMError):
    """Bad configuration: unknown key, wrong type, bad value."""

    exit_code = 2


class InputError(CrossBFMError):
    """Bad input data (a malformed BVH file, a robot model missing a joint, ...)."""


class StageNotImplementedError(CrossBFMError):
    """A registered stage whose implementation has not landed yet."""

    exit_code = 5


class StageFailedError(CrossBFMError):
    """One or more units of a stage failed; finished units are kept in the store."""


class LockHeldError(CrossBFMError):
    """Another run holds the workspace lock."""

    exit_code = 3


class IntegrityError(CrossBFMError):
    """A stored artifact no longer matches the hash recorded in its manifest."""

    exit_code = 4


class FingerprintError(CrossBFMError):
    """A value that cannot be hashed canonically was offered to a content key."""

    exit_code = 2
