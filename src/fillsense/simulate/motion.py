"""One lift episode on a fine time grid: hand and container trajectories, grip closure,
load transfer from table to hand, liquid slosh and the grip controller.

Everything a sensor measures is derived from this state by physics; nothing here looks at the
class label, only at the container's geometry and mass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fillsense.simulate.containers import Container, G

DT = 0.002  # s; fine enough for 50 Hz sensors and the 80 ms grip controller


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def _uniform(rng: np.random.Generator, bounds) -> float:
    lo, hi = (bounds, bounds) if np.isscalar(bounds) else bounds
    return float(rng.uniform(lo, hi))


@dataclass(frozen=True)
class EpisodeKnobs:
    """Timing and motion of an episode; ranges are drawn uniformly per episode."""

    idle_s: float
    approach_s: tuple[float, float]
    close_s: float
    lift_s: tuple[float, float]
    move_s: tuple[float, float]
    place_s: tuple[float, float]
    release_s: float
    retreat_s: tuple[float, float]
    lift_height_m: tuple[float, float]
    move_amplitude_m: tuple[float, float]
    move_frequency_hz: tuple[float, float]
    position_jitter_m: float
    table_position: tuple[float, float]
    grasp_height_frac: tuple[float, float]


@dataclass(frozen=True)
class GripKnobs:
    """The hand's grip controller and contact mechanics."""

    base_force_n: tuple[float, float]  # minimum total normal force
    slip_margin: float  # normal force kept above load / mu
    friction_mu: tuple[float, float]
    tau_s: float  # controller lag
    slosh_hz: tuple[float, float]
    slosh_damping: float
    slosh_mass_fraction: dict  # share of the content that sloshes, by fill


@dataclass
class Motion:
    """State on the grid ``t`` (s from the recording start)."""

    t: np.ndarray
    hand: np.ndarray  # (N, 3) palm centre
    container: np.ndarray  # (N, 3) container base centre
    acc: np.ndarray  # (N, 3) container acceleration
    closure: np.ndarray  # (N,) 0 open .. 1 closed
    contact: np.ndarray  # (N,) 0..1 finger force ramp (contact made)
    carried: np.ndarray  # (N,) share of the weight carried by the hand (table: rest)
    load: np.ndarray  # (N, 3) force the hand exerts on the container (N)
    normal: np.ndarray  # (N,) total grip normal force (N)
    slosh: np.ndarray  # (N, 2) liquid surface displacement (m), drives surface tilt
    mass: float
    mu: float
    grasp_height: float
    times: dict[str, float]
    held: tuple[float, float]  # ground truth held window (s): contact force past half

    def at(self, stamps: np.ndarray, name: str) -> np.ndarray:
        """Linear interpolation of a grid array at sensor times."""
        a = getattr(self, name)
        if a.ndim == 1:
            return np.interp(stamps, self.t, a)
        return np.stack([np.interp(stamps, self.t, a[:, i]) for i in range(a.shape[1])], 1)


def plan_motion(
    rng: np.random.Generator,
    container: Container,
    fill: str,
    fill_level: float,
    episode: EpisodeKnobs,
    grip: GripKnobs,
) -> Motion:
    """Draw one episode. Random draws come in a fixed order that does not depend on the fill,
    so the same seed gives the same trajectory for every fill of a container."""
    e = episode
    durations = {
        k: _uniform(rng, getattr(e, k + "_s"))
        for k in ("idle", "approach", "close", "lift", "move", "place", "release", "retreat")
    }
    p0 = (
        np.array([*e.table_position, 0.0]) + np.r_[rng.uniform(-1, 1, 2) * e.position_jitter_m, 0.0]
    )
    start = np.array([0.30, -0.40, 0.25]) + rng.uniform(-0.04, 0.04, 3)
    approach_yaw = np.arctan2(p0[1] + 0.40, p0[0] - 0.0) + rng.normal(0, 0.15)
    grasp_frac = _uniform(rng, e.grasp_height_frac)
    lift_h = _uniform(rng, e.lift_height_m)
    amp = rng.uniform(*e.move_amplitude_m, 3) * np.array([1.0, 1.0, 0.5])
    freq = rng.uniform(*e.move_frequency_hz, 3)
    phase = rng.uniform(0, 2 * np.pi, 3)
    base_force = _uniform(rng, grip.base_force_n)
    mu = _uniform(rng, grip.friction_mu)
    slosh_hz = _uniform(rng, grip.slosh_hz)
    place_offset = np.r_[rng.normal(0, 0.005, 2), 0.0]

    edges = np.cumsum(
        [0.0]
        + [
            durations[k]
            for k in (
                "idle",
                "approach",
                "close",
                "lift",
                "move",
                "place",
                "release",
                "retreat",
                "idle",
            )
        ]
    )
    names = ["idle", "approach", "close", "lift", "move", "place", "release", "retreat", "end"]
    times = dict(zip(names, edges[1:], strict=True))
    t = np.arange(0.0, edges[-1] + DT, DT)

    h = container.height
    if container.grasp == "side":
        r = container.size[0] + 0.015
        grasp_height = grasp_frac * h
        offset = np.array([-r * np.cos(approach_yaw), -r * np.sin(approach_yaw), grasp_height])
    else:
        grasp_height = 0.8 * h
        offset = np.array([0.0, 0.0, h + 0.02])
    grasp_at = p0 + offset

    def seg(t0: float, t1: float) -> np.ndarray:
        return _min_jerk((t - t0) / (t1 - t0))

    hand = start + seg(times["approach"] - durations["approach"], times["approach"])[:, None] * (
        grasp_at - start
    )
    # Container displacement while held: lift, move (returns to zero), put back.
    lift = seg(times["lift"] - durations["lift"], times["lift"])
    place = seg(times["place"] - durations["place"], times["place"])
    tau = np.clip((t - times["lift"]) / durations["move"], 0, 1)
    envelope = np.sin(np.pi * tau) ** 2
    wiggle = (
        envelope[:, None]
        * amp
        * np.sin(2 * np.pi * freq * (t - times["lift"])[:, None] + phase)
        * (tau > 0)[:, None]
    )
    disp = (
        (lift - place)[:, None] * np.array([0, 0, lift_h]) + wiggle + place[:, None] * place_offset
    )
    hand = hand + disp
    retreat = seg(times["retreat"] - durations["retreat"], times["retreat"])
    hand = hand + retreat[:, None] * (start - (grasp_at + place_offset))
    container_pos = p0 + disp

    vel = np.gradient(container_pos, DT, axis=0)
    acc = np.gradient(vel, DT, axis=0)

    closure = seg(times["close"] - durations["close"], times["close"]) - seg(
        times["release"] - durations["release"], times["release"]
    )
    contact = np.clip((closure - 0.6) / 0.4, 0.0, 1.0)
    # Load passes from the table to the fingers as the lift starts, back as it is put down.
    t_lift0, t_place1 = times["lift"] - durations["lift"], times["place"]
    carried = _min_jerk((t - t_lift0) / 0.15) - _min_jerk((t - (t_place1 - 0.15)) / 0.15)

    mass = container.mass(fill_level)
    # Liquid slosh: a damped oscillator driven by horizontal acceleration; its reaction adds to
    # the horizontal load. A full bottle has no free surface to slosh with.
    slosh_frac = grip.slosh_mass_fraction.get(fill, 0.0) if container.liquid else 0.0
    m_slosh = slosh_frac * fill_level * container.content_full
    w, zeta = 2 * np.pi * slosh_hz, grip.slosh_damping
    x = np.zeros((len(t), 2))
    v = np.zeros(2)
    for k in range(1, len(t)):
        a_rel = -acc[k, :2] - 2 * zeta * w * v - w * w * x[k - 1]
        v = v + a_rel * DT
        x[k] = x[k - 1] + v * DT
    slosh_acc = np.gradient(np.gradient(x, DT, axis=0), DT, axis=0)
    load = carried[:, None] * (mass * (acc + np.array([0, 0, G])))
    load[:, :2] += carried[:, None] * m_slosh * slosh_acc

    # Grip controller: keep the normal force a margin above what friction needs, with lag.
    need = grip.slip_margin * np.linalg.norm(load, axis=1) / mu
    command = np.maximum(base_force, need)
    lagged = np.empty_like(command)
    lagged[0] = command[0]
    alpha = DT / grip.tau_s
    for k in range(1, len(t)):
        lagged[k] = lagged[k - 1] + alpha * (command[k] - lagged[k - 1])
    normal = contact * lagged

    held_idx = np.flatnonzero(contact >= 0.5)
    held = (float(t[held_idx[0]]), float(t[held_idx[-1]]))
    return Motion(
        t=t,
        hand=hand,
        container=container_pos,
        acc=acc,
        closure=closure,
        contact=contact,
        carried=carried,
        load=load,
        normal=normal,
        slosh=x,
        mass=mass,
        mu=mu,
        grasp_height=grasp_height,
        times=times,
        held=held,
    )
