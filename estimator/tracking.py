"""Where the core looks for tags in each camera's frame: the whole frame, or, while tracking,
the tags of the camera's previous frame where the filter now predicts them (refined straight
from the predicted corners, or searched in a box around each), with a periodic full-frame
search for new tags.

:class:`CameraChannel` is one camera of the vehicle (model, mount, what its last frames found,
its counters); :class:`TagTracker` decides and runs the detection for a channel, given the
filter's pose. Both are the core's (:class:`estimator.core.EstimatorCore`); neither changes
the filter.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator.camera import Camera
from estimator.tagmap import tag_corners

#: Direct tracking takes a tag whose predicted corners are at least this far inside the image
#: (OpenCV's ArUco minDistanceToBorder, 3 px); one nearer the border is searched in its box.
TRACK_BORDER_PX = 3.0


@dataclass
class CameraChannel:
    """One camera of the vehicle: its model, mount (T_cv, vehicle -> camera), what its last
    frames found (ROI tracking) and its counters."""

    name: str
    camera: Camera
    T_cv: np.ndarray
    prev_ids: set = field(default_factory=set)   # known tags found in its previous frame
    frames_since_full: int = 0
    full_pending: bool = False                    # the periodic full-frame search is due (search_new_tags)
    frame_shape: tuple | None = None              # (height, width) the camera was checked for
    frame_size_error: str | None = None
    last_seq: int | None = None
    last_seen_us: int | None = None               # capture time of its last frame with a tag accepted
    counters: dict = field(default_factory=lambda: dict(frames=0, frames_late=0, frames_repeated=0, detections=0,
                                                        tags_used=0, tags_gated=0, frames_wrong_size=0))


class TagTracker:
    """The detection of one vehicle's frames (``detector``: ``detect(image, camera, rois)`` and
    ``track(image, predicted, camera)``, :class:`estimator.detect.Detector`). ``counters``: the
    core's, where it counts ``detect_full``, ``detect_boxes``, ``detect_tracked`` and
    ``detect_full_after``."""

    def __init__(self, detector, tagmap, counters: dict, roi_tracking: bool = True, full_frame_every: int = 15,
                 direct_tracking: bool = True):
        self.detector = detector
        self.tagmap = tagmap
        self.counters = counters
        self.roi_tracking = bool(roi_tracking)
        self.direct_tracking = bool(direct_tracking)
        self.full_frame_every = max(1, int(full_frame_every))

    def predicted_corners(self, ch: CameraChannel, T_vi: np.ndarray, ids, border: list | None = None):
        """Where the filter's pose ``T_vi`` puts tags ``ids`` in the (distorted) image of camera
        ``ch``: (id, (4, 2) corners) of those in view. A tag predicted across the image border
        makes it None (search the full frame instead), or with ``border`` (a list), is appended
        there instead of to the result."""
        cam = ch.camera
        tags = [self.tagmap[i] for i in sorted(ids)]
        if not tags:
            return []
        if cam.width is None or cam.height is None:
            raise ValueError(f"camera {ch.name!r}: predicted corners need the image size (Camera.for_frame gives it)")
        T_ct = (ch.T_cv @ T_vi) @ np.stack([t.T_it for t in tags])                           # (M, 4, 4)
        corners = np.stack([tag_corners(t.size) for t in tags])                              # (M, 4, 3)
        p_c = np.einsum("mij,mkj->mki", T_ct[:, :3, :3], corners) + T_ct[:, None, :3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):   # a tag behind the camera: skipped below
            uv_all = cam.project(p_c)                                                        # all tags at once
        # behind the camera or seen from the back: not visible
        hidden = (p_c[..., 2] < 0.05).any(axis=1) | (np.einsum("mi,mi->m", T_ct[:, :3, 2], T_ct[:, :3, 3]) >= 0)
        out = []
        for n, tag in enumerate(tags):
            if hidden[n]:
                continue
            uv = uv_all[n]
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            if hi[0] < 0 or hi[1] < 0 or lo[0] > cam.width - 1 or lo[1] > cam.height - 1:
                continue  # outside the image
            # with ``border`` (direct tracking), a tag nearer the border than OpenCV's marker
            # search takes one (minDistanceToBorder) is left to that search in its box too
            margin = 0.0 if border is None else TRACK_BORDER_PX
            if not (cam.in_image(lo, margin) and cam.in_image(hi, margin)):
                if border is None:
                    return None  # entering or leaving the image: the full frame decides
                border.append((tag.id, uv))
                continue
            out.append((tag.id, uv))
        return out

    @staticmethod
    def boxes(predicted, margin_px: float = 20.0, grow: float = 0.5):
        """(id, (x0, y0, x1, y1)) around predicted corners, grown by ``grow`` of the size plus ``margin_px``."""
        boxes = []
        for tag_id, uv in predicted:
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            m = grow * float((hi - lo).max()) + margin_px
            boxes.append((tag_id, (lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m)))
        return boxes

    def detect(self, image, ch: CameraChannel, T_vi: np.ndarray, tracking: bool):
        """Full-frame detection, or, while ``tracking`` (the filter's pose ``T_vi`` is good), only
        the tags of camera ``ch``'s previous frame where the filter now predicts them: with
        ``direct_tracking`` refined straight from the predicted corners and checked against
        their codes (Detector.track), a marker search in a box around each tag that fails that
        (or around all, without). After one of those tags was not found again, the whole frame
        is searched; and every ``full_frame_every``-th frame, for new tags: with direct tracking
        after the frame's estimate is out (:meth:`search_new_tags`), else in its place."""
        pred = None
        border: list | None = [] if self.direct_tracking else None
        tracking = self.roi_tracking and tracking and bool(ch.prev_ids)
        due = ch.frames_since_full >= self.full_frame_every - 1
        if tracking and due and self.direct_tracking and not ch.full_pending:
            # the periodic search for new tags waits until this frame's estimate is out
            # (search_new_tags); for a caller that does not ask for it, it is the next frame's
            ch.full_pending, due = True, False
        if tracking and not due:
            pred = self.predicted_corners(ch, T_vi, ch.prev_ids, border=border)
        if not pred:
            ch.frames_since_full = 0
            ch.full_pending = False
            self.counters["detect_full"] += 1
            dets = self.detector.detect(image, camera=ch.camera)
            ch.prev_ids = {int(d.tag_id) for d in dets if int(d.tag_id) in self.tagmap}
            return dets
        ch.frames_since_full += 1
        if self.direct_tracking:
            dets, missed = self.detector.track(image, dict(pred), camera=ch.camera)
            self.counters["detect_tracked"] += len(dets)
        else:
            dets, missed = [], [i for i, _ in pred]
        # a tag leaving the image (predicted across its border) is searched in its box, and
        # not missed when it is gone: new tags come in with the full frames
        if missed or border:
            self.counters["detect_boxes"] += 1
            lost = set(missed)
            boxes = self.boxes([(i, uv) for i, uv in pred if i in lost] + (border or []))
            have = {d.tag_id for d in dets}
            dets = dets + [d for d in self.detector.detect(image, camera=ch.camera, rois=[b for _, b in boxes])
                           if d.tag_id not in have]
            dets.sort(key=lambda d: d.tag_id)
        found = {int(d.tag_id) for d in dets}
        # A tag lost from its box (occluded, left the image, or the prediction is off): say so
        # by leaving the set empty, so the next frame searches everywhere.
        ch.prev_ids = found if {i for i, _ in pred} <= found else set()
        return dets

    def search_new_tags(self, image, ch: CameraChannel, tracking: bool) -> int:
        """The periodic full-frame search of camera ``ch``, due after its frame's estimate is out
        (:meth:`estimator.core.EstimatorCore.search_new_tags`); ``tracking``: the core still
        tracks. Returns how many tags it added; does nothing when no search is due."""
        if not ch.full_pending:
            return 0
        ch.full_pending = False
        ch.frames_since_full = 0
        if image is None or not tracking or not ch.prev_ids:
            return 0        # lost meanwhile: the next frame searches the whole frame anyway
        self.counters["detect_full"] += 1
        self.counters["detect_full_after"] += 1
        found = {int(d.tag_id) for d in self.detector.detect(image, camera=ch.camera)}
        new = {i for i in found if i in self.tagmap} - ch.prev_ids
        ch.prev_ids |= new
        return len(new)
