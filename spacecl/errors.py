"""The typed errors a user of spacecl catches.

Every message names what was wrong, where (file, body, field, argument) and, where there is one, the
command that fixes it. No module of this package depends on anything heavier than the standard library,
so both `codegen` and `runtime` raise these.
"""


class SpaceclError(Exception):
    """Base class of every error spacecl raises on purpose."""


class ModelError(SpaceclError, ValueError):
    """A model file that cannot describe a physical system (names the file, body and field)."""


class ShapeError(SpaceclError, ValueError):
    """An argument of the wrong shape (names the function, the argument, expected and received)."""


class NonFiniteError(SpaceclError, ValueError):
    """A NaN or infinite value in an input (names the function, the argument and the first bad entry)."""


class LibraryError(SpaceclError, RuntimeError):
    """The compiled library is missing, cannot be built or cannot be loaded."""


class StaleLibraryError(LibraryError):
    """A compiled library or a generated folder that does not match the model (says which command fixes it)."""


class StaleGeneratedError(SpaceclError, RuntimeError):
    """generated/ differs from what codegen/ produces from the model files (names the first stale file)."""


class ScenarioError(SpaceclError, ValueError):
    """A scenario file that cannot be run (names the file and the key)."""


class OutputError(SpaceclError, OSError):
    """A result that could not be written or read (names the file; says what was written before)."""


class MissingDependency(SpaceclError, ImportError):
    """An optional dependency that a command needs is not installed (says which extra installs it)."""


class InputWarning(UserWarning):
    """A model or scenario file that is legal but suspicious (names the file and the key, says why)."""


class SimulationDiverged(SpaceclError, RuntimeError):
    """A run that produced a non-finite state or estimate; `result` holds what was logged up to then."""

    def __init__(self, message: str, result=None):
        super().__init__(message)
        self.result = result


class SimulationInterrupted(SpaceclError, KeyboardInterrupt):
    """A run stopped by Ctrl-C (or SIGTERM, which the CLI turns into one); `result` holds the complete steps."""

    def __init__(self, message: str, result=None):
        super().__init__(message)
        self.result = result
