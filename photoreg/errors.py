"""Error types. The CLI turns each into a one-line message and an exit status."""


class PhotoregError(Exception):
    """Base class for errors photoreg reports to the user."""

    exit_code = 1


class InputError(PhotoregError):
    """A file or argument the user gave is invalid. Exit status 2."""

    exit_code = 2

    def __init__(self, path, problem: str):
        self.path = str(path) if path is not None else None
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class RegistrationFailed(PhotoregError):
    """Registration ran but its result cannot be trusted. Exit status 3."""

    exit_code = 3


class ModelsLeftOut(PhotoregError):
    """Some input models connect to no other model and were left out of the result. Exit status 4."""

    exit_code = 4

    def __init__(self, message: str, left_out=()):
        self.left_out = list(left_out)
        super().__init__(message)
