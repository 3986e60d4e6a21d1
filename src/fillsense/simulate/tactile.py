"""The five fingertip force sensors of the hand (Seed Robotics style: raw counts)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fillsense.simulate.containers import Container
from fillsense.simulate.motion import Motion

FINGERS = ("thumb", "index", "middle", "ring", "little")


@dataclass(frozen=True)
class TactileKnobs:
    """Contact mechanics and sensor imperfections. Ranges are drawn per episode."""

    sensor_ids: tuple[int, ...]
    # Probability that a finger within reach of the wall closes onto it, per grasp type
    # (thumb..little); a finger beyond the wall's edge never touches.
    contact_prob: dict
    finger_spacing_m: float  # between neighbouring fingers along the hand
    edge_margin_m: float  # a fingertip closer than this to the wall's edge slides off
    placement_sd_m: float  # where along the wall the hand lands, per episode
    normal_spread: float  # Dirichlet concentration of the fingers' normal-force shares
    sensed_load_share: tuple[float, float]  # rest is carried by palm/phalanges
    load_spread: float  # Dirichlet concentration of the load around the normal shares
    finger_angle_sd_deg: float  # fingertip rotation on the surface
    placement_wobble: float  # normal-force shifts while moving
    counts_per_newton: float
    gain_spread: float  # per sensor axis, relative; the same in every recording
    offset_sd_counts: float  # per sensor axis, the same in every recording
    episode_offset_sd_counts: float  # re-zeroing error per episode
    noise_sd_counts: float
    drift_sd_counts_per_s: float
    dropout_prob: float  # a message lacks one sensor


class FingertipSensors:
    """Per-episode contact layout and sensor calibration, drawn from ``rng``."""

    def __init__(
        self,
        rng: np.random.Generator,
        container: Container,
        grasp_height: float,
        knobs: TactileKnobs,
        hardware: np.random.Generator,
    ) -> None:
        k = knobs
        self.knobs = k
        self.grasp = container.grasp
        n = len(FINGERS)
        # Where each finger lands on the wall: the four fingers spread along the hand around
        # the grasp point (up the side of a standing container, along a box's long side); the
        # thumb opposes them at the grasp point. A short can leaves the little finger below
        # its bottom more often than a tall bottle does.
        if container.grasp == "side":
            centre, lo, hi = grasp_height, 0.0, container.contact_span
        else:
            half = container.contact_span / 2
            centre, lo, hi = rng.normal(0, k.placement_sd_m), -half, half
        along = centre + k.finger_spacing_m * np.array([0.0, 1.5, 0.5, -0.5, -1.5])
        reach = (along >= lo + k.edge_margin_m) & (along <= hi - k.edge_margin_m)
        self.touching = reach & (rng.uniform(size=n) < np.asarray(k.contact_prob[container.grasp]))
        self.touching[0] = True  # the thumb opposes the fingers in both grasps
        # The thumb balances the fingers' push; the fingers share theirs unevenly.
        others = rng.dirichlet(np.full(n - 1, k.normal_spread)) * self.touching[1:]
        others = others / others.sum() if others.sum() > 0 else others
        self.normal_share = np.r_[0.5, 0.5 * others]
        # Friction-held contacts carry the load roughly in proportion to how hard they press.
        load = rng.dirichlet(k.load_spread * self.normal_share + 1e-3) * self.touching
        self.load_share = load / load.sum() * rng.uniform(*k.sensed_load_share)
        self.angle = np.deg2rad(rng.normal(0, k.finger_angle_sd_deg, n))
        self.wobble_f = rng.uniform(0.1, 0.5, n)
        self.wobble_phase = rng.uniform(0, 2 * np.pi, n)
        # The same hand in every recording: gains and zero offsets belong to the sensors;
        # each episode adds only a small re-zeroing error.
        self.gain = k.counts_per_newton * (
            1 + hardware.uniform(-k.gain_spread, k.gain_spread, (n, 3))
        )
        self.offset = hardware.normal(0, k.offset_sd_counts, (n, 3)) + rng.normal(
            0, k.episode_offset_sd_counts, (n, 3)
        )
        self.drift = rng.normal(0, k.drift_sd_counts_per_s, (n, 3))
        self.noise_seed = int(rng.integers(2**31))

    def forces(self, motion: Motion, stamps: np.ndarray) -> np.ndarray:
        """True contact forces (N) in each fingertip's frame: (n, 5, [fx, fy, fz]), z = normal,
        x along the finger, y across it."""
        normal_total = motion.at(stamps, "normal")
        load = motion.at(stamps, "load")
        wobble = 1 + self.knobs.placement_wobble * np.sin(
            2 * np.pi * self.wobble_f * stamps[:, None] + self.wobble_phase
        )
        normal = normal_total[:, None] * self.normal_share * wobble
        # The fingers press along the grip axis; shear is the load across it.
        if self.grasp == "side":
            i = int(np.argmax(motion.contact))
            grip_axis = motion.container[i, :2] - motion.hand[i, :2]
            grip_axis = grip_axis / (np.linalg.norm(grip_axis) + 1e-9)
        else:
            grip_axis = np.array([1.0, 0.0])
        tangent = np.array([-grip_axis[1], grip_axis[0]])
        along_tangent = load[:, :2] @ tangent
        vertical = load[:, 2]
        # Side grasp: fingers horizontal, gravity pulls across them (y); top grasp: fingers
        # point down, gravity pulls along them (x).
        local = (
            np.stack([along_tangent, vertical], 1)
            if self.grasp == "side"
            else np.stack([vertical, along_tangent], 1)
        )
        shear = local[:, None, :] * self.load_share[None, :, None]
        c, s = np.cos(self.angle), np.sin(self.angle)
        shear = np.stack(
            [c * shear[..., 0] - s * shear[..., 1], s * shear[..., 0] + c * shear[..., 1]], -1
        )
        # Friction caps the shear a fingertip can carry: past it the contact slips.
        limit = motion.mu * normal
        mag = np.linalg.norm(shear, axis=-1)
        shear *= np.minimum(1.0, limit / np.maximum(mag, 1e-9))[..., None]
        return np.concatenate([shear, normal[..., None]], -1)

    def counts(self, forces: np.ndarray, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw int64 counts (n, 5, 3) and which sensors each message carries (n, 5)."""
        k = self.knobs
        rng = np.random.default_rng(self.noise_seed)
        noise = rng.normal(0, k.noise_sd_counts, forces.shape)
        raw = self.offset + self.gain * forces + self.drift * stamps[:, None, None] + noise
        present = np.ones(forces.shape[:2], bool)
        drop = rng.uniform(size=len(stamps)) < k.dropout_prob
        present[np.flatnonzero(drop), rng.integers(0, forces.shape[1], drop.sum())] = False
        return np.rint(raw).astype(np.int64), present
