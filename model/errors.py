"""Errors the engine raises for bad input: each carries a stable code that the CLI and the service report."""


class ScanError(ValueError):
    """A scan (or an option) the engine refuses.

    ``code`` is a stable machine-readable string (``unsupported_type``, ``too_large``, ``unparsable``,
    ``empty``, ``non_finite``, ``too_few_points``, ``too_many_points``, ``bad_option``); ``status`` is the HTTP
    status the service answers with (415, 413 or 422).
    """

    def __init__(self, code: str, message: str, status: int = 422):
        super().__init__(message)
        self.code = code
        self.message = message
        self.status = status

    def to_dict(self) -> dict:
        return {"code": self.code, "message": self.message}
