"""A distance field: the distance to a point cloud, precomputed once on a voxel grid.

Asking a KD-tree for the nearest model point of every frame point costs ~140 ms for 90k
points; a grid of precomputed distances answers the same question with one gather (~2 ms).
The grid is axis-aligned in the frame of the model (the workcell frame), clamped at `clamp`
and stored as uint8 steps of clamp / 255. Only distances below the clamp matter, which no
library's 3D transform exploits: OpenCV's exact 2D transform of each slice, then along the
third axis a minimum over the slices within the clamp (squared distances are separable),
gives the exact squared distances up to the clamp: a field of 12M voxels (a camera-frame
field, one per view of a session without poses) in 0.21 s against 1.8 s for scipy.ndimage's
exact 3D transform of the whole grid. A table turns the integer squared distance into the
step as scipy's distances were turned into steps: the same steps, but where a distance lies
exactly half-way between two steps (the float rounding of scipy's own sum decided there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from labeler.errors import LabelError


@dataclass
class DistanceField:
    """distance(p) for (N, 3) points p in the model frame.

    origin: (3,) corner of voxel (0, 0, 0); voxel: edge in m; steps: (X, Y, Z) uint8 grid of
    distances in units of clamp / 255; outside the grid every distance is `clamp`.
    """

    origin: np.ndarray
    voxel: float
    clamp: float
    steps: np.ndarray
    _padded: np.ndarray | None = field(default=None, repr=False, compare=False)
    _lut: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.steps.shape)  # type: ignore[return-value]

    @property
    def upper(self) -> np.ndarray:
        """(3,) far corner of the grid."""
        return self.origin + self.voxel * np.array(self.shape)

    @classmethod
    def build(
        cls, points: np.ndarray, lo: np.ndarray, hi: np.ndarray, voxel: float, clamp: float
    ) -> DistanceField:
        """Field over the box [lo, hi] of the distance to (N, 3) `points` (model frame)."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        shape = np.maximum(np.ceil((hi - lo) / voxel).astype(np.int64), 1)
        if int(np.prod(shape + 2)) >= 2**24:
            raise LabelError(
                f"distance field of {shape.tolist()} voxels is too large; expected a box of "
                f"at most 16M voxels (raise field_voxel_m from {voxel})"
            )
        pts = np.asarray(points, np.float64)
        idx = np.floor((pts - lo) / voxel).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        if not inside.any():
            raise LabelError(
                f"no background model point lies in the distance field box {lo.round(3).tolist()}"
                f" .. {hi.round(3).tolist()}; is the model in workcell coordinates?"
            )
        occupied = np.zeros(tuple(shape), bool)
        occupied[tuple(idx[inside].T)] = True
        table, reach, far = _step_table(voxel, clamp)
        return cls(lo, float(voxel), float(clamp), table[_squared_distances(occupied, reach, far)])

    @property
    def T_voxel_model(self) -> np.ndarray:
        """(4, 4) model frame -> padded voxel coordinates (voxel units; the grid is padded by
        one voxel of `clamp` on every side, so voxel (0, 0, 0) of `steps` is at 1, 1, 1)."""
        S = np.eye(4)
        S[:3, :3] /= self.voxel
        S[:3, 3] = 1.0 - self.origin / self.voxel
        return S

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 distances (m) of (N, 3) model-frame points; `clamp` outside the grid."""
        if len(points) == 0:
            return np.zeros(0, np.float32)
        q = cv2.transform(
            np.ascontiguousarray(points, np.float32).reshape(-1, 1, 3),
            self.T_voxel_model[:3].astype(np.float32),
        )
        return self.lookup_voxels(q)

    def lookup_voxels(self, q: np.ndarray) -> np.ndarray:
        """(N,) float32 distances (m) of (N, 1, 3) float32 points in padded voxel coordinates
        (see T_voxel_model). OpenCV per-channel clamps and a float32 index (exact below 2^24
        voxels) keep this near 2 ms for 300k points."""
        if self._padded is None:
            X, Y, Z = self.shape
            pad = np.full((X + 2, Y + 2, Z + 2), 255, np.uint8)
            pad[1:-1, 1:-1, 1:-1] = self.steps
            self._padded = pad.ravel()
            self._lut = np.arange(256, dtype=np.float32) * np.float32(self.clamp / 255.0)
        X, Y, Z = self.shape
        q = np.ascontiguousarray(q, np.float32).reshape(-1, 1, 3)
        a = cv2.max(q, (0.0, 0.0, 0.0, 0.0))
        a = cv2.min(a, (X + 1.0, Y + 1.0, Z + 1.0, 0.0))
        a = np.floor(a).reshape(-1, 1, 3)
        strides = np.array([[(Y + 2) * (Z + 2), Z + 2, 1]], np.float32)
        flat = cv2.transform(a, strides).reshape(-1).astype(np.int32)
        assert self._lut is not None
        return np.take(self._lut, np.take(self._padded, flat))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "field_origin": self.origin,
            "field_voxel": np.array(self.voxel),
            "field_clamp": np.array(self.clamp),
            "field_steps": self.steps,
        }

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> DistanceField:
        return cls(
            np.asarray(d["field_origin"], np.float64),
            float(d["field_voxel"]),
            float(d["field_clamp"]),
            np.asarray(d["field_steps"], np.uint8),
        )


def _step_table(voxel: float, clamp: float) -> tuple[np.ndarray, int, int]:
    """(table, reach, far): table[n] = the uint8 step of a voxel whose nearest occupied
    voxel is sqrt(n) voxels away, computed from the voxel offsets (a, b, c) with
    a^2 + b^2 + c^2 = n as scipy.ndimage computed a distance from them; far: the smallest
    n whose step is 255 (the clamp), as is every larger one's (table[far] = 255); reach:
    an offset beyond it on any axis is past the clamp."""
    reach = int(np.ceil(clamp / voxel)) + 1
    a = np.stack(np.meshgrid(*[np.arange(reach + 1)] * 3, indexing="ij"))  # (3, r, r, r)
    offsets = a.astype(np.float64) * voxel
    dist = np.sqrt(np.add.reduce(offsets * offsets, axis=0))
    step = np.round(np.minimum(dist, clamp) * (255.0 / clamp)).astype(np.uint8).ravel()
    n = (a * a).sum(axis=0).ravel()
    far = int(n[step == 255].min())
    table = np.full(far + 1, 255, np.uint8)
    near = n < far
    table[n[near]] = step[near]
    return table, reach, far


def _squared_distances(occupied: np.ndarray, reach: int, far: int) -> np.ndarray:
    """(X, Y, Z) squared distances in voxels to the nearest occupied voxel, exact below
    `far` (<= reach^2) and `far` for every larger one: OpenCV's exact 2D transform of each
    (Y, Z) slice, then the minimum over the slices x + k, |k| <= reach, of k^2 plus the
    slice's value (OpenCV's saturating adds: uint8 when far fits, as with the defaults)."""
    dtype = np.uint8 if far <= 255 else np.uint16 if far <= 65535 else np.int32
    free = (~occupied).view(np.uint8)
    X = occupied.shape[0]
    plane = np.empty(occupied.shape, dtype)
    for i in range(X):
        if free[i].all():  # no occupied voxel in the slice
            plane[i] = far
            continue
        d = cv2.distanceTransform(free[i], cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        np.minimum(np.rint(d * d), far, out=d)
        plane[i] = d
    rows = plane.reshape(X, -1)  # slice x = row x
    out = rows.copy()
    for k in range(1, min(reach, X - 1) + 1):
        if k * k >= far:
            break
        np.minimum(out[:-k], cv2.add(rows[k:], k * k), out=out[:-k])
        np.minimum(out[k:], cv2.add(rows[:-k], k * k), out=out[k:])
    return np.minimum(out, far, out=out).reshape(occupied.shape)
