"""The one error type a stage raises for bad input or an impossible survey.

The command line prints ``str(error)`` as a single line and exits non-zero.
"""

from __future__ import annotations


class PipelineError(Exception):
    """A failure the user can act on, located as precisely as is known.

    Parameters
    ----------
    message : what is wrong, in a few words
    file : the file concerned (a name or path), if any
    line : the 1-based line number in that file (the CSV header is line 1)
    column : the column or key concerned
    value : the offending value, shown quoted
    """

    def __init__(self, message: str, *, file=None, line=None, column=None, value=None):
        self.message = message
        self.file = None if file is None else str(file)
        self.line = line
        self.column = column
        self.value = value
        super().__init__(str(self))

    def __str__(self) -> str:
        where = []
        if self.file is not None:
            where.append(self.file)
        if self.line is not None:
            where.append(f"line {self.line}")
        if self.column is not None:
            where.append(f"column {self.column}")
        text = ", ".join(where)
        if self.value is not None:
            text += f"{': ' if text else ''}value {self.value!r}"
        text = f"{text}: {self.message}" if text else self.message
        return " ".join(text.split())  # one line, whatever the message holds
