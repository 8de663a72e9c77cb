"""Known errors: the CLI turns each into a one-line message and exit code 1."""


class SlamError(Exception):
    """Base class of every error the user can fix (bad input, bad config)."""


class DatasetError(SlamError):
    """A dataset folder is missing, malformed or inconsistent; the message says what to fix."""


class ConfigError(SlamError):
    """A config file or a --set override is invalid."""


class TrajectoryFormatError(SlamError):
    """A trajectory file (TUM, KITTI, Open3D .log) has a malformed line."""
