"""Online texture fusion over a video's key frames, in the caller's process.

Key frames are chosen by motion and sharpness (keyframes.py), each is
extracted (view.py), merged into the texels' best views (state.py) and kept
for its partial texture; coverage is known at any time, and texture() fills
what no frame saw (fill.py). FuserBase is what this fuser and the background
one (background.py) share: the key-frame choice and the named results.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from vrmi.hand import HandModel, RestHand
from vrmi.texture.atlas import build_atlas
from vrmi.texture.keyframes import KeptKeyFrames, KeyFrame, KeyFrameChooser, SeenKeyFrame, sharpness_factor
from vrmi.texture.options import FusionOptions
from vrmi.texture.state import TextureState
from vrmi.texture.view import ViewSample, extract_view

MIN_VIEW_TEXELS = 50  # a view that saw fewer texels than this is not merged
RESULTS = ("texture", "confidence", "coverage", "keyframes", "views")


class FuserBase(ABC):
    """Online texture fusion for the pose pipeline:

    fuser = TextureFuser(model, rest, K, width, height)  # or BackgroundFuser
    for each tracked frame: fuser.add(bgr, quats, translation, time_s)
    fuser.texture(), fuser.confidence(), fuser.coverage(), fuser.keyframes()
    """

    def __init__(self, model: HandModel, rest: RestHand, K: np.ndarray, width: int,
                 height: int, size: int = 1024, options: FusionOptions | None = None):
        self.options = options or FusionOptions(size=size)
        self.model, self.rest, self.K = model, rest, np.asarray(K, np.float64)
        self.width, self.height = int(width), int(height)
        self.atlas = build_atlas(model, self.options.size)
        self.chooser = KeyFrameChooser(model, rest, self.K, self.width, self.height, self.options)

    def add(self, frame_bgr: np.ndarray, quats: np.ndarray, translation: np.ndarray,
            time_s: float) -> bool:
        """Offer one tracked frame. Returns True when it is used as a key frame.

        frame_bgr: (H, W, 3) uint8; quats: (J, 4) (x, y, z, w); translation: (3,) m.
        Cheap for a frame that is not a key frame (one posing, one Laplacian).
        """
        self._check_open("add")
        chosen = self.chooser.consider(frame_bgr, quats, translation, time_s)
        if chosen is None:
            return False
        verts, rel_sharp = chosen
        if not self._merge(frame_bgr, verts, time_s, rel_sharp):
            return False
        self.chooser.take(quats, translation, time_s)
        return True

    def add_key(self, frame_bgr: np.ndarray, quats: np.ndarray, translation: np.ndarray,
                time_s: float, rel_sharp: float = 1.0) -> bool:
        """Merge a frame chosen as a key frame elsewhere (a KeyFrameChooser with these
        options: `vrmi process` chooses them while refining, so that the frames refined are
        the frames fused). rel_sharp: its sharpness over the recent median, as the chooser
        gave it. False when it was not taken, as for add()."""
        self._check_open("add_key")
        verts, _ = self.model.pose(self.rest, quats, translation)
        return self._merge(frame_bgr, verts, time_s, rel_sharp)

    @property
    def frames_seen(self) -> int:
        return self.chooser.frames_seen

    @property
    def frames_rejected_blur(self) -> int:
        return self.chooser.frames_rejected_blur

    @abstractmethod
    def _check_open(self, what: str) -> None:
        """Raises RuntimeError when the fuser can no longer take frames or give results."""

    @abstractmethod
    def _merge(self, frame_bgr: np.ndarray, verts: np.ndarray, time_s: float,
               rel_sharp: float) -> bool:
        """Merge one key frame posed as verts (V, 3); False when it was not taken."""

    @abstractmethod
    def results(self, *names: str) -> tuple[Any, ...]:
        """Several results of the same merged views: names from RESULTS."""

    @abstractmethod
    def flush(self) -> None:
        """Wait until every key frame handed in is merged."""

    @abstractmethod
    def close(self) -> None:
        """Release what the fuser holds."""

    def texture(self) -> np.ndarray:
        """(T, T, 3) uint8 BGR albedo in the model's UV layout."""
        return self.results("texture")[0]

    def confidence(self) -> np.ndarray:
        """(T, T) uint8, 0 where filled in (see TextureState.confidence)."""
        return self.results("confidence")[0]

    def coverage(self) -> dict[str, float]:
        """{'palm', 'back', 'total'}: share of that surface seen, 0-1, once every key frame
        handed in is merged, like the other results."""
        return self.results("coverage")[0]

    def keyframes(self) -> list[KeyFrame]:
        """Each key frame's partial texture so far, delit with the lighting fitted over every
        view merged."""
        return self.results("keyframes")[0]

    @property
    def views(self) -> int:
        """Views merged so far (every key frame handed in included)."""
        return self.results("views")[0]


class TextureFuser(FuserBase):
    """Texture fusion in the caller's process: every key frame is merged before add()
    returns, and `state` holds the merged views."""

    def __init__(self, model: HandModel, rest: RestHand, K: np.ndarray, width: int,
                 height: int, size: int = 1024, options: FusionOptions | None = None):
        super().__init__(model, rest, K, width, height, size, options)
        o = self.options
        self.state = TextureState(self.atlas, o.slots, o.agree, o.sharpen)
        self._kept = KeptKeyFrames()

    def _merge(self, frame_bgr: np.ndarray, verts: np.ndarray, time_s: float,
               rel_sharp: float) -> bool:
        self.add_view(frame_bgr, verts, time_s, rel_sharp=rel_sharp)
        return True

    def add_view(self, image: np.ndarray, vertices: np.ndarray, time_s: float = 0.0,
                 mask: np.ndarray | None = None, rel_sharp: float = 1.0,
                 origin: tuple[int, int] = (0, 0)) -> ViewSample:
        """Merge one posed view unconditionally; returns its sample.

        image: (h, w, 3) uint8 BGR, the camera's frame or a crop of it whose top-left pixel
        lies at origin (x, y) in the frame; vertices: (V, 3) camera space; mask: (h, w) the
        hand's segmentation or None (view.py); rel_sharp: the frame's sharpness over the recent
        median (sharpness_factor).
        """
        K = self.K.copy()
        K[:2, 2] -= origin
        view = extract_view(self.atlas, vertices, K, image, self.options.edge_px, mask)
        if len(view.texels) < MIN_VIEW_TEXELS:
            return view
        weight = view.weight * sharpness_factor(rel_sharp)
        self.state.add(view.texels, view.colour, view.normal, weight)
        if self.options.keep_keyframes:
            self._kept.offer(lambda: SeenKeyFrame.of_view(time_s, view, weight, rel_sharp,
                                                          self.state.coverage()))
        return view

    def results(self, *names: str) -> tuple[Any, ...]:
        """Several results of the same merged views: names from RESULTS."""
        return tuple(self._result(name) for name in names)

    def _result(self, name: str) -> Any:
        if name == "keyframes":
            return self._kept.delit(self.state.lighting)
        if name == "views":
            return self.state.views
        if name not in RESULTS:
            raise KeyError(name)
        return getattr(self.state, name)()

    def _check_open(self, what: str) -> None:
        """Always open: the merged views live here, and stay."""

    def flush(self) -> None:
        """Nothing to wait for: every key frame is merged as it comes."""

    def close(self) -> None:
        """Nothing to release: the results stay available."""
