"""The one exception type the command line turns into a one-sentence message.

Raise `UserError` for anything the user can fix (a typo in a task name, a missing dataset,
a malformed params.yaml); its message says what is wrong and how to fix it. Anything else is
a bug and keeps its traceback.
"""

import difflib
from typing import Iterable


class UserError(Exception):
    """Bad input: the message is one sentence naming the problem and the fix."""


def unknown(kind: str, name: str, choices: Iterable[str], fix: str = "") -> UserError:
    """`unknown <kind> 'x' (did you mean 'y'?): choose one of ...`: a typo names its closest match (difflib)."""
    choices = list(choices)
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.6)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return UserError(f"unknown {kind} '{name}'{hint}: choose one of {', '.join(choices)}{fix}.")
