"""The importer's domain error."""

from __future__ import annotations

from collections.abc import Sequence


class ImportFailure(ValueError):
    """A source that cannot be imported; ``str()`` is one line naming the file and every bad field in it.

    ``file`` is the file's path relative to the source (``rig.yaml``, ``k1/intrinsics.json``,
    ``k1/depth/1000.png``); ``problems`` are ``"field: what is wrong"`` phrases.
    """

    def __init__(self, file: str, problems: Sequence[str] | str) -> None:
        self.file = file
        self.problems = (problems,) if isinstance(problems, str) else tuple(problems)
        super().__init__(f"{file}: {'; '.join(self.problems)}")
