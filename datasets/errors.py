"""The one error family of datasets."""


class SessionError(Exception):
    """A session archive, import or export is missing, corrupt or inconsistent."""
