"""Session files: the per-frame hand poses of one recording, in an MCAP container.

Write with SessionWriter, read with open_session; the file layout is in docs/session.md.
"""

from vrmi.recording.session import Session, SessionError, open_session
from vrmi.recording.writer import SessionWriter, check_writable
from vrmi.records import Intrinsics, PoseFrame, SessionHeader

__all__ = ["Intrinsics", "PoseFrame", "Session", "SessionError", "SessionHeader",
           "SessionWriter", "check_writable", "open_session"]
