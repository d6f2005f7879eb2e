"""User-facing errors.

Anything a user can cause (bad file, bad option, absurd grid) raises `UserError`;
the CLI turns it into one line on stderr and exit status 2, never a traceback.
"""


class UserError(ValueError):
    """A problem with the user's input, reported as one line without a traceback.

    Line breaks in the message (say, from a library's error text) are folded into spaces,
    so the one-line promise holds whatever is quoted.
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(" ".join(str(message).split()))
