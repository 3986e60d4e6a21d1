"""Containers, fill levels and the classes built from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G = 9.81  # m/s^2


@dataclass(frozen=True)
class Container:
    """A container as the physics and the renderer see it (SI units)."""

    name: str
    kind: str  # renderer kind: bottle | spam | can
    size: tuple[float, float, float]  # cylinder (r, r, h) or box (dx, dy, dz)
    grasp: str  # side | top
    mass_empty: float  # kg
    content_full: float  # kg of content when full
    liquid: bool  # content sloshes and shows through the wall
    visual_fill: dict[str, float]  # liquid height / container height per fill
    # Wall stiffness across the grip (N/m) per fill: an empty PET bottle gives under the
    # fingers, water in a capped bottle stiffens it, a steel can barely gives.
    stiffness: dict[str, float]

    @property
    def shape(self) -> str:
        """What the fingers close on: a curved wall (cylinder) or a flat face (box)."""
        return "box" if self.kind == "spam" else "cylinder"

    @property
    def height(self) -> float:
        return self.size[2]

    @property
    def grip_width(self) -> float:
        """Distance between opposing contact faces: diameter, or the box's short side."""
        return 2 * self.size[0] if self.kind != "spam" else min(self.size[0], self.size[1])

    @property
    def contact_span(self) -> float:
        """Length of the wall the four fingers can spread along: the height for a side grasp
        of a standing container, the box's long side for a top grasp."""
        return self.height if self.grasp == "side" else max(self.size[0], self.size[1])

    def mass(self, fill_level: float) -> float:
        return self.mass_empty + fill_level * self.content_full

    def squeeze(self, normal_n: np.ndarray, fill: str) -> np.ndarray:
        """How far the grip presses the opposing walls together (m), capped at a third of the
        width (a crushed bottle stops giving)."""
        return np.minimum(normal_n / self.stiffness[fill], self.grip_width / 3)


@dataclass(frozen=True)
class ClassSpec:
    label: str
    container: str
    fill: str


def build_containers(spec: dict) -> dict[str, Container]:
    out = {}
    for name, c in spec.items():
        try:
            out[name] = Container(
                name=name,
                kind=c["kind"],
                size=tuple(c["size"]),
                grasp=c["grasp"],
                mass_empty=float(c["mass_empty"]),
                content_full=float(c["content_full"]),
                liquid=bool(c["liquid"]),
                visual_fill=dict(c.get("visual_fill", {})),
                stiffness={k: float(v) for k, v in c["stiffness"].items()},
            )
        except KeyError as e:
            raise ValueError(f"containers.{name}: missing field {e.args[0]!r}") from None
        if min(out[name].stiffness.values(), default=0.0) <= 0:
            raise ValueError(f"containers.{name}.stiffness: each fill needs a value > 0 (N/m)")
        if out[name].grasp not in ("side", "top"):
            raise ValueError(
                f"containers.{name}.grasp must be side or top, got {out[name].grasp!r}"
            )
    return out
