"""Per-frame 3D reconstruction of the hand from RGB-D (the original system's first method, made real-time).

Entry point: ``reconstruct(source, session_path, params)``; sources come from
``open_recording`` (TUM, Redwood/Open3D, plain folders), ``StereoSource``,
``MonocularSource`` or ``open_camera`` (OAK-D, RealSense). One frame at a time:
``reconstruct_frame``; several views of one hand: ``reconstruct_views``.
Meshes go into the session as Draco blobs on MESH_CHANNEL; ``export_meshes``
writes them as PLY or GLB. Stages and formats: docs/reconstruction.md.
"""

from vrmi.capture import load_intrinsics
from vrmi.reconstruct.codec import CodecParams, decode_mesh, encode_mesh
from vrmi.reconstruct.geometry import Cloud, Mesh
from vrmi.reconstruct.pipeline import (
           METHODS,
           FrameResult,
           ReconstructParams,
           Report,
           reconstruct_frame,
           reconstruct_views,
)
from vrmi.reconstruct.pointcloud import CloudParams
from vrmi.reconstruct.realtime import RealtimeParams
from vrmi.reconstruct.registration import RegistrationParams
from vrmi.reconstruct.rgbd import EmptyFrameError, RGBDFrame, make_frame
from vrmi.reconstruct.sources import open_recording
from vrmi.reconstruct.storage import MESH_CHANNEL, export_meshes, read_meshes, reconstruct
from vrmi.reconstruct.surface import BallPivotingParams, PoissonParams

__all__ = ["reconstruct", "reconstruct_frame", "reconstruct_views", "export_meshes", "read_meshes",
           "open_recording", "load_intrinsics", "make_frame", "encode_mesh", "decode_mesh",
           "ReconstructParams", "CloudParams", "RealtimeParams", "PoissonParams", "BallPivotingParams",
           "RegistrationParams", "CodecParams", "RGBDFrame", "Cloud", "Mesh", "FrameResult", "Report",
           "EmptyFrameError", "METHODS", "MESH_CHANNEL"]
