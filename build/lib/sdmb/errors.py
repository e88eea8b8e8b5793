"""The one exception type the command line turns into a one-sentence message.

Raise `UserError` for anything the user can fix (a typo in a task name, a missing dataset,
a malformed params.yaml); its message says what is wrong and how to fix it. Anything else is
a bug and keeps its traceback.
"""


class UserError(Exception):
    """Bad input: the message is one sentence naming the problem and the fix."""
