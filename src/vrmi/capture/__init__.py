"""Where frames come from: video files, image folders, single images, webcams,
and the camera intrinsics that go with them.

Entry points: ``open_source(spec) -> FrameSource``, ``read_image(path) -> image`` and
``load_intrinsics(path, width, height) -> Intrinsics``.
"""

from vrmi.capture.intrinsics import DEFAULT_HFOV_DEG, check_intrinsics, default_intrinsics, load_intrinsics
from vrmi.capture.source import Frame, FrameSource, check_image_header, open_source, read_image, sorted_images

__all__ = ["open_source", "Frame", "FrameSource", "load_intrinsics", "default_intrinsics",
           "DEFAULT_HFOV_DEG", "sorted_images", "check_intrinsics", "read_image", "check_image_header"]
