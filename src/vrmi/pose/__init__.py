"""Pose from video: MediaPipe keypoints, anatomical IK and reprojection fitting,
one shape per recording, One Euro smoothing.

Entry point: ``track(source, TrackOptions(...)) -> Track``; refine.py tightens
the fitted poses on the hand's silhouette (``refine_pose``, ``refine_track``).
"""

from vrmi.pose.sequence import Track, TrackOptions, track

__all__ = ["track", "Track", "TrackOptions"]
