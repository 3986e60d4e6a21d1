"""Containers, fill levels and the classes built from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G = 9.81  # m/s^2


@dataclass(frozen=True)
class Container:
    """One physical container instance as the physics and the renderer see it (SI units)."""

    instance: str  # this object, e.g. bottle_1l0
    container: str  # what the classes name, e.g. bottle: the label is container + fill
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


FIELDS = ("kind", "size", "grasp", "mass_empty", "content_full", "liquid", "stiffness")


def _instance(container: str, instance: str, c: dict) -> Container:
    key = f"containers.{container}" + (f".instances.{instance}" if instance != container else "")
    if missing := [f for f in FIELDS if f not in c]:
        raise ValueError(f"{key}: missing field(s) {missing} (see conf/simulate.yaml)")
    out = Container(
        instance=instance,
        container=container,
        kind=c["kind"],
        size=tuple(float(v) for v in c["size"]),
        grasp=c["grasp"],
        mass_empty=float(c["mass_empty"]),
        content_full=float(c["content_full"]),
        liquid=bool(c["liquid"]),
        visual_fill=dict(c.get("visual_fill") or {}),
        stiffness={k: float(v) for k, v in c["stiffness"].items()},
    )
    if len(out.size) != 3 or min(out.size) <= 0:
        raise ValueError(f"{key}.size: three lengths > 0 (m), got {list(out.size)}")
    if min(out.stiffness.values(), default=0.0) <= 0:
        raise ValueError(f"{key}.stiffness: each fill needs a value > 0 (N/m)")
    if out.grasp not in ("side", "top"):
        raise ValueError(f"{key}.grasp must be side or top, got {out.grasp!r}")
    return out


def build_containers(spec: dict) -> dict[str, Container]:
    """Every instance by its name. A container's settings hold for each of its ``instances``
    unless the instance sets its own; a container without instances is its one instance."""
    out: dict[str, Container] = {}
    for name, c in spec.items():
        shared = {k: v for k, v in c.items() if k != "instances"}
        instances = c.get("instances") or {name: {}}
        if not isinstance(instances, dict):
            raise ValueError(
                f"containers.{name}.instances: a mapping of instance name to its settings, "
                f"got {type(instances).__name__}"
            )
        for inst, own in instances.items():
            if inst in out:
                raise ValueError(
                    f"containers.{name}.instances.{inst}: the name is taken by an instance of "
                    f"{out[inst].container}; instance names are unique across containers"
                )
            out[inst] = _instance(name, inst, {**shared, **(own or {})})
    return out


def instances_of(containers: dict[str, Container]) -> dict[str, list[str]]:
    """Each container's instance names, in config order."""
    out: dict[str, list[str]] = {}
    for c in containers.values():
        out.setdefault(c.container, []).append(c.instance)
    return out
