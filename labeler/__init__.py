"""Frames in, masks out: pipeline2d, pipeline3d, fuse, quality, batch runner."""

from labeler.errors import LabelError

__all__ = ["LabelError"]
