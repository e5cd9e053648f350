"""The one exception type oscarm raises for bad input, so the CLI can print it as one line."""


class OscarmError(Exception):
    """Bad input or an unusable environment, described in one line that names the culprit.

    Raised for malformed model files, invalid parameters, missing frames, unsupported joints,
    corrupt generated code, a missing C compiler, or arrays of the wrong shape. The command line
    prints ``oscarm: error: <message>`` and exits with status 2.
    """
