"""The exception oscarm raises for bad input, and the warning it gives for doubtful input.

Both are one line that names the culprit, so the CLI can print them as ``oscarm: error: ...``
and ``oscarm: warning: ...``.
"""


class OscarmError(Exception):
    """Bad input or an unusable environment, described in one line that names the culprit.

    Raised for malformed model files, invalid parameters, missing frames, unsupported joints,
    corrupt generated code, a missing C compiler, or arrays of the wrong shape. The command line
    prints ``oscarm: error: <message>`` and exits with status 2.
    """


class OscarmWarning(UserWarning):
    """Input oscarm accepts but reinterprets, said in one line (e.g. a joint whose URDF limits are
    lower = upper, read as no limit). The command line prints ``oscarm: warning: <message>`` on
    stderr unless ``--quiet``."""
