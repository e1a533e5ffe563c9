"""The toolkit's own exceptions.

Library code raises these and never prints or exits; the CLI turns them into a
one-line message and a non-zero exit status.
"""


class GscError(Exception):
    """Base class of every error gsc-replay reports to its user."""


class LogFormatError(GscError):
    """A file is not a readable log (not MCAP, corrupt, truncated, wrong format version)."""


class TopicError(GscError):
    """A log lacks a topic that the requested operation needs."""


class ConfigError(GscError):
    """A setting is out of range or unknown."""


class InputFileError(GscError):
    """An input that is not a log (a config, a results store, a manifest, a stage file, a trace) cannot be read
    as one: a special file, too large, not UTF-8, nested too deep, a number too long, or not valid JSON/TOML/npz."""


class OutputExistsError(GscError):
    """An output file exists and overwriting was not asked for."""


class OutputWriteError(GscError):
    """An output could not be written (a full disk, a read-only filesystem, no permission, a path under a file);
    nothing is left under its name."""


class LockedError(GscError):
    """A directory is being written by another gsc-replay process."""


class InfeasibleSeedError(GscError):
    """No draw of a recording seed gives an episode the arm can perform (every waypoint reachable, every segment
    within the joint limits)."""


class RobotDescriptionError(GscError):
    """A robot description given with ``--urdf`` cannot be the twin's: unreadable, not a URDF, or not a 7-joint
    arm (revolute joints in one chain) with a two-finger (prismatic) gripper."""
