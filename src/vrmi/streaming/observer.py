"""The seam through which a room's live traffic reaches whoever else hears it: other server
instances, and the clinic's recorder of live takes (vrmi.clinic.live).

A room (rooms.Room) tells its observers what it sends its doctors here; the clinic's fanout
(vrmi.clinic.fanout) carries it to the same room on the other instances,
which take it in through Room.remote_pose, remote_state and remote_notice: those push to
their own doctors only and never call an observer, so nothing echoes back and forth. The
streaming layer knows nothing of the broker behind it.
"""

from __future__ import annotations

from typing import Protocol


class RoomObserver(Protocol):
    def pose(self, room_id: str, frame: bytes) -> None:
        """An accepted pose frame of the patient connected here (bytes as the patient sent them)."""

    def state(self, room_id: str, message: bytes) -> None:
        """This instance's own state message of the room, on every change (patient, stream)."""

    def notice(self, room_id: str, message: bytes, in_state: bool) -> None:
        """Any other control message to the room's doctors (a blob stored, the room closed);
        in_state: a later state message tells what it does (outbox.Viewer.push_control)."""
