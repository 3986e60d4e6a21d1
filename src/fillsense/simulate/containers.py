"""Containers, fill levels and the classes built from them."""

from __future__ import annotations

from dataclasses import dataclass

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

    @property
    def height(self) -> float:
        return self.size[2]

    @property
    def grip_width(self) -> float:
        """Distance between opposing contact faces: diameter, or the box's short side."""
        return 2 * self.size[0] if self.kind != "spam" else min(self.size[0], self.size[1])

    def mass(self, fill_level: float) -> float:
        return self.mass_empty + fill_level * self.content_full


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
            )
        except KeyError as e:
            raise ValueError(f"containers.{name}: missing field {e.args[0]!r}") from None
        if out[name].grasp not in ("side", "top"):
            raise ValueError(
                f"containers.{name}.grasp must be side or top, got {out[name].grasp!r}"
            )
    return out
