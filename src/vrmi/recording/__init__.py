"""Session files: the per-frame hand poses of one recording, in an MCAP container.

Write with SessionWriter, read with open_session; the file layout is in docs/session.md.
"""

from vrmi.recording.session import Session, SessionError, SessionWriter, check_writable, open_session
from vrmi.records import Intrinsics, PoseFrame, SessionHeader

__all__ = ["Intrinsics", "PoseFrame", "Session", "SessionError", "SessionHeader",
           "SessionWriter", "check_writable", "open_session"]
