"""The one error family of labeler."""


class LabelError(Exception):
    """A frame cannot be labeled (missing background, bad input, failed alignment)."""
