"""The one base class of the project's expected failures.

A bad file, a bad argument or a missing prerequisite raises a subclass of `OneRigError` with a
one-line message that names the file and the problem; `python -m onerig` prints that line and
exits 2. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations


class OneRigError(ValueError):
    pass
