"""A local lighting change: the soft shadow of a person or of the arm across the workcell.

A real workcell is lit by ceiling luminaires; a person standing beside the robot, or the
arm's own upper links, block part of that light over a region of the shelf bin or tote, and
the shadow moves from round to round. The simulator's light is one directional light plus
ambient, so the occluder is a capsule (a segment with a radius) in world space between the
light and the workcell: a point whose ray toward the light passes within the radius loses
the occluded share (`opacity`) of the directional light, the ambient stays.

Soft edges: the luminaire is an area source of angular radius `LIGHT_RADIUS_RAD` (a 0.6 m
fixture 2.5 m away is ~0.12 rad), so the penumbra's half-width at a point is its distance
to the occluder along the light times tan(LIGHT_RADIUS_RAD): ~6 cm for a person 0.5 m
away, ~2 cm for an arm link 0.2 m away. Shapes: a person's shoulder/torso is a capsule of
radius 0.12-0.18 m, 0.5-0.9 m from the workcell; an arm link one of radius 0.035-0.05 m,
0.15-0.35 m away. Opacity 0.5-0.9 of the directional part: with the workcell's ambient of
0.45 the shadowed surfaces lose 20-50 % of their brightness, as under office lighting.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

LIGHT_RADIUS_RAD = 0.12  # angular radius of the luminaire seen from the workcell


@dataclass
class LightOccluder:
    """A capsule blocking the directional light. a, b: (3,) segment ends in world
    coordinates (m); radius: m; opacity: share of the directional light it blocks (0..1);
    kind: "person" or "arm" (what it stands for)."""

    a: np.ndarray
    b: np.ndarray
    radius: float
    opacity: float
    kind: str = "person"

    def to_dict(self) -> dict[str, Any]:
        return {
            "a": np.asarray(self.a).tolist(),
            "b": np.asarray(self.b).tolist(),
            "radius": float(self.radius),
            "opacity": float(self.opacity),
            "kind": self.kind,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LightOccluder:
        return cls(
            np.asarray(d["a"], float),
            np.asarray(d["b"], float),
            float(d["radius"]),
            float(d["opacity"]),
            str(d.get("kind", "person")),
        )

    def transformed(self, T: np.ndarray) -> LightOccluder:
        """The same occluder with its ends mapped by the (4, 4) pose T."""
        R, t = T[:3, :3], T[:3, 3]
        return LightOccluder(R @ self.a + t, R @ self.b + t, self.radius, self.opacity, self.kind)

    def blocked(self, points: np.ndarray, light_dir: np.ndarray) -> np.ndarray:
        """(N,) float32 share of the directional light blocked at (N, 3) points (same frame
        as the occluder), light_dir: (3,) unit vector toward the light. The light is
        parallel, so the test is 2D in the plane across it: distance of the point's
        projection to the segment's projection against radius +- penumbra."""
        L = np.asarray(light_dir, np.float64)
        L = L / np.linalg.norm(L)
        e1 = np.cross(L, [0.0, 0.0, 1.0] if abs(L[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(L, e1)
        B = np.stack([e1, e2, L], axis=1).astype(np.float32)  # columns: e1, e2, L
        q = np.asarray(points, np.float32) @ B  # (N, 3): in-plane (2) and along the light
        a, b = self.a @ B, self.b @ B
        ab = (b - a)[:2]
        denom = max(float(ab @ ab), 1e-12)
        s = ((q[:, 0] - a[0]) * ab[0] + (q[:, 1] - a[1]) * ab[1]) / np.float32(denom)
        np.clip(s, 0.0, 1.0, out=s)
        dx = q[:, 0] - (a[0] + s * ab[0])
        dy = q[:, 1] - (a[1] + s * ab[1])
        d = np.sqrt(dx * dx + dy * dy)
        along = (a[2] + s * (b[2] - a[2])) - q[:, 2]  # > 0: the occluder is toward the light
        w = np.maximum(along, 0.0) * np.float32(np.tan(LIGHT_RADIUS_RAD)) + np.float32(1e-3)
        # smoothstep from fully blocked (d <= r - w) to free (d >= r + w)
        x = np.clip((np.float32(self.radius) + w - d) / (2 * w), 0.0, 1.0)
        out = x * x * (3.0 - 2.0 * x) * np.float32(self.opacity)
        out[along <= 0] = 0.0
        return out.astype(np.float32)


def draw_occluder(
    rng: np.random.Generator, interior: np.ndarray, T_world_workcell: np.ndarray, light_dir
) -> LightOccluder:
    """A person's or an arm's capsule between the light (world light_dir, (3,) toward it)
    and a random point of the (2, 3) interior box (workcell frame), lying across the light
    at a random angle, so its shadow covers part of the interior."""
    L = np.asarray(light_dir, float)
    L = L / np.linalg.norm(L)
    lo, hi = np.asarray(interior, float)
    target = T_world_workcell[:3, :3] @ rng.uniform(lo, hi) + T_world_workcell[:3, 3]
    if rng.random() < 0.5:
        kind, radius, dist, half = "person", rng.uniform(0.12, 0.18), rng.uniform(0.5, 0.9), 0.3
    else:
        kind, radius, dist, half = "arm", rng.uniform(0.035, 0.05), rng.uniform(0.15, 0.35), 0.25
    e1 = np.cross(L, [0.0, 0.0, 1.0] if abs(L[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(L, e1)
    angle = rng.uniform(0.0, np.pi)
    axis = np.cos(angle) * e1 + np.sin(angle) * e2
    center = target + dist * L + rng.uniform(-0.5, 0.5) * radius * np.cross(L, axis)
    return LightOccluder(
        center - half * axis,
        center + half * axis,
        float(radius),
        float(rng.uniform(0.5, 0.9)),
        kind,
    )
