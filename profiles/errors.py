"""The one error type of profile handling: a list of problems, each naming its field."""

from __future__ import annotations

from collections.abc import Iterable

from physics.params import Problem


class UserError(Exception):
    """An error the user caused and can fix (bad input, missing file or rig): printed as one line, no traceback.

    `exit_code` is what the CLI returns for it.
    """

    exit_code = 1


class UsageError(UserError):
    """A command line that cannot be run as given (a bad option value or combination): exit status 2, as
    argparse's own usage errors. (The CLI also gives 2 to any `UserError` whose message names an option first.)"""

    exit_code = 2


class ProfileError(UserError, ValueError):
    """A profile (file, payload or edit) that cannot be accepted.

    `problems` lists every finding; `str()` gives one line per problem, `field: message`.
    """

    def __init__(self, problems: Iterable[Problem]):
        self.problems = list(problems) or [Problem("profile", "invalid")]
        super().__init__("\n".join(str(p) for p in self.problems))

    exit_code = 2

    @property
    def first_line(self) -> str:
        more = len(self.problems) - 1
        return str(self.problems[0]) + (f" (and {more} more)" if more else "")
