"""Session files: the per-frame hand poses of one recording, in an MCAP container.

Write with SessionWriter, read with open_session; the records they hold are vrmi.records';
the file layout is in docs/session.md.
"""

from vrmi.recording.session import AngleSeries, Session, SessionError, open_session
from vrmi.recording.writer import SessionWriter, check_writable, partial_path

__all__ = ["AngleSeries", "Session", "SessionError", "SessionWriter", "check_writable", "open_session",
           "partial_path"]
