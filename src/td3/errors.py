"""User-facing errors. Each message is one line that names the problem and the fix; the CLI prints it
without a traceback."""


class TD3Error(Exception):
    """Base of every error td3 raises on purpose."""


class ConfigError(TD3Error, ValueError):
    """An invalid setting."""


class EnvError(TD3Error, ValueError):
    """An environment td3 cannot train on, or one that cannot be made."""


class NonFiniteError(TD3Error, FloatingPointError):
    """NaN or inf in an observation or reward."""


class RunDirError(TD3Error, FileExistsError):
    """A run directory that is missing, foreign, or holds a different run."""


class RunLockedError(RunDirError):
    """A run directory (or sweep) another td3 process is writing: wait for it, or stop it."""


class CheckpointError(TD3Error, ValueError):
    """A checkpoint that is corrupt, truncated, foreign, or does not match the run."""


class RenderError(TD3Error, RuntimeError):
    """An environment that cannot render frames (no offscreen OpenGL, missing renderer package)."""


class ExportError(TD3Error, ValueError):
    """A policy that cannot be exported as asked (existing output, unknown format, missing extra)."""


class CompareError(TD3Error, ValueError):
    """Groups of runs that cannot be compared as asked (no common tasks, no reference, too few runs)."""


class WriteError(TD3Error, OSError):
    """A file td3 could not write: no space left, a read-only or vanished directory, a quota."""


class MemoryLimitError(TD3Error, MemoryError):
    """A setting that needs more memory than the machine has."""


def write_error(err: OSError, path: object) -> WriteError:
    """``err`` from writing ``path`` as one line: what could not be written, where, and why."""
    if isinstance(err, WriteError):
        return err
    reason = err.strerror or str(err) or type(err).__name__
    return WriteError(f"could not write {path}: {reason}")
