"""Pose from video: MediaPipe keypoints, anatomical IK and reprojection fitting,
one shape per recording, One Euro smoothing.

Entry point: ``track(source, TrackOptions(...)) -> Track``.
"""

from vrmi.pose.pipeline import Track, TrackOptions, track

__all__ = ["track", "Track", "TrackOptions"]
