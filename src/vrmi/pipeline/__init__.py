"""The jobs the commands and the server run, each one call or one object over the stages.

offline (process_recording: a recording -> a session and its report), live (LiveJob: a
live source tracked and published to a sink.PoseSink), upload (prepare_upload, deliver: a
session -> a room's blobs), photos (texture_job: two photos -> the skin texture),
session_files (export_session, write_overlay). Their parts: tracker (LiveTracker, the pose
stage one frame at a time), live_texture (LiveTexture, fusion beside a stream),
transmission (the texture as WebP), handmodel (a stream's hello and hand GLB), threads
(processes started on one BLAS thread each).
"""
