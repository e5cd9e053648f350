"""The exceptions oscarm raises for bad input, and the warning it gives for doubtful input.

Every message is one line that names the culprit, so the CLI can print it as
``oscarm: error: ...`` (exit status 2) or ``oscarm: warning: ...``. Each specific class also
derives from the built-in exception a Python user would catch for that kind of problem, so
``except ValueError`` keeps working around oscarm calls:

================  =====================  ==========================================================
class             also a                 raised for
================  =====================  ==========================================================
OscarmError       Exception              the base of all of them: anything the user can mend
InvalidValue      ValueError             a value out of range, of the wrong shape, or not one of
                                         the allowed names
InvalidType       TypeError              a value of the wrong type (a string for a number, ...)
MissingFile       FileNotFoundError      a file or folder that does not exist
FileProblem       OSError                a file that cannot be read or written (permissions, a
                                         folder where a file should be, a full disk), or a
                                         generated folder or saved result that is corrupt
InternalError     RuntimeError           a state oscarm should never reach: a bug to report
================  =====================  ==========================================================
"""


class OscarmError(Exception):
    """Bad input or an unusable environment, described in one line that names the culprit.

    Raised for malformed model files, invalid parameters, missing frames, unsupported joints,
    corrupt generated code, a missing C compiler, or arrays of the wrong shape. The command line
    prints ``oscarm: error: <message>`` and exits with status 2.
    """


class InvalidValue(OscarmError, ValueError):
    """A value out of range, of the wrong shape, or not one of the allowed names."""


class InvalidType(OscarmError, TypeError):
    """A value of the wrong type, e.g. a string where a number belongs."""


class MissingFile(OscarmError, FileNotFoundError):
    """A file or folder that does not exist."""


class FileProblem(OscarmError, OSError):
    """A file that cannot be read or written: permissions, a folder in the way, a full disk."""


class InternalError(OscarmError, RuntimeError):
    """A state oscarm should never reach (a bug): the message says what was found."""


def file_problem(exc: OSError, doing: str = "") -> OscarmError:
    """The one-line error for an ``OSError``, naming the file and, if given, what was being done
    (e.g. ``file_problem(exc, "writing the report")``)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    culprit = ": ".join(str(x) for x in (doing, exc.filename) if x)
    cls = MissingFile if isinstance(exc, FileNotFoundError) else FileProblem
    return cls(f"{culprit}: {reason}" if culprit else reason)


class OscarmWarning(UserWarning):
    """Input oscarm accepts but reinterprets, said in one line (e.g. a joint whose URDF limits are
    lower = upper, read as no limit). The command line prints ``oscarm: warning: <message>`` on
    stderr unless ``--quiet``."""


def warn(message: str) -> None:
    """Issue an :class:`OscarmWarning` attributed to the first caller outside oscarm (the user's
    line, not the library's), so that Python's filter says it once per place that asked."""
    import sys
    import warnings

    frame, level = sys._getframe(1), 2
    while frame is not None and (frame.f_globals.get("__name__") or "").partition(".")[0] == "oscarm":
        frame, level = frame.f_back, level + 1
    warnings.warn(OscarmWarning(message), stacklevel=level)
