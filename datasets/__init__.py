"""On-disk formats: the session archive, importers, exporters, the review report.

Sits below collector and labeler: both read and write sessions through datasets.session.
"""

from datasets.errors import SessionError

__all__ = ["SessionError"]
