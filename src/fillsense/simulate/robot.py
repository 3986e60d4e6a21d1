"""The right arm and hand: joint positions from the trajectory, efforts from gravity and
inertia of the arm and the payload through the arm's lever arms, friction and motor noise."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fillsense.simulate.containers import Container, G
from fillsense.simulate.motion import Motion
from fillsense.simulate.tactile import FINGERS

ARM_JOINTS = tuple(f"r_joint{i}" for i in range(1, 9))
HAND_JOINTS = tuple(f"r_{f}_{j}" for f in FINGERS for j in (1, 2, 3))
JOINT_NAMES = ARM_JOINTS + HAND_JOINTS  # 23, the order the simulated driver publishes


@dataclass(frozen=True)
class ArmKnobs:
    """Arm geometry, masses and the motors' imperfections."""

    shoulder: tuple[float, float, float]
    upper_arm_m: float
    forearm_m: float
    upper_arm_kg: float
    forearm_kg: float
    hand_kg: float
    friction_nm: tuple[float, float]  # Coulomb friction per joint, the same in every recording
    roll_sd_rad: float  # the planner's roll habits (upper arm, forearm, wrist), per episode
    viscous_nms: float
    effort_noise_sd: float  # motor-current noise, N m
    effort_offset_sd: float  # calibration offset per joint, the same in every recording
    effort_episode_offset_sd: float  # drift per episode, N m
    position_noise_rad: float  # arm joints
    velocity_noise_rads: float
    finger_wrap_rad: dict  # per shape, the three joints of a finger closed on the reference width
    finger_reference_width_m: float
    finger_free_rad: tuple[float, float, float]  # a finger that meets nothing closes this far
    finger_placement_sd_rad: float  # how each finger settles on the wall, per episode
    finger_position_noise_rad: float
    finger_effort_per_n: float  # finger motor effort per newton of grip
    finger_effort_noise_sd: float
    finger_effort_drift_sd: float  # the small finger motors drift less per episode


class Arm:
    def __init__(
        self,
        rng: np.random.Generator,
        container: Container,
        fill: str,
        touching: np.ndarray,
        knobs: ArmKnobs,
        hardware: np.random.Generator,
    ) -> None:
        k = knobs
        self.knobs, self.container, self.fill = k, container, fill
        n = len(JOINT_NAMES)
        # Joint friction belongs to the robot's gearboxes, the same in every recording.
        self.friction = hardware.uniform(*k.friction_nm, n)
        # Motor calibration offsets belong to the robot; episodes add thermal drift.
        drift = np.r_[np.full(8, k.effort_episode_offset_sd), np.full(15, k.finger_effort_drift_sd)]
        self.offset = hardware.normal(0, k.effort_offset_sd, n) + rng.normal(0, 1, n) * drift
        self.roll = rng.normal(0, k.roll_sd_rad, 3)  # upper-arm, forearm, wrist roll habits
        self.touching = np.asarray(touching, bool)
        self.placement = rng.normal(0, k.finger_placement_sd_rad, len(FINGERS))
        self.noise_seed = int(rng.integers(2**31))

    def finger_angles(self, closure: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """(n, 15) finger joint angles. A finger on the wall wraps a curved wall with all three
        joints and meets a flat face with the first; a narrower wall, or one the grip squeezes
        in (an empty bottle), closes it further. A finger that misses closes fully."""
        k = self.knobs
        width = self.container.grip_width - self.container.squeeze(normal, self.fill)
        wrap = np.asarray(k.finger_wrap_rad[self.container.shape], float)
        on = (k.finger_reference_width_m / width)[:, None, None] * wrap + self.placement[:, None]
        free = np.broadcast_to(np.asarray(k.finger_free_rad, float), on.shape)
        angles = np.where(self.touching[None, :, None], on, free).reshape(len(closure), -1)
        return closure[:, None] * angles

    def _kinematics(self, palm: np.ndarray):
        k = self.knobs
        s = np.asarray(k.shoulder)
        back = np.array([0.0, 0.0, 0.08]) if self.container.grasp == "top" else None
        if back is None:
            horiz = palm[:, :2] - s[:2]
            back = np.c_[
                -0.08 * horiz / np.linalg.norm(horiz, axis=1, keepdims=True), np.zeros(len(palm))
            ]
        wrist = palm + back
        d_vec = wrist - s
        yaw = np.arctan2(d_vec[:, 1], d_vec[:, 0])
        d = np.hypot(d_vec[:, 0], d_vec[:, 1])
        reach = np.clip(np.hypot(d, d_vec[:, 2]), 0.05, k.upper_arm_m + k.forearm_m - 1e-3)
        l1, l2 = k.upper_arm_m, k.forearm_m
        elbow_bend = np.pi - np.arccos(np.clip((l1**2 + l2**2 - reach**2) / (2 * l1 * l2), -1, 1))
        pitch = np.arctan2(d_vec[:, 2], d) + np.arccos(
            np.clip((l1**2 + reach**2 - l2**2) / (2 * l1 * reach), -1, 1)
        )
        u = np.c_[np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)]
        elbow = s + l1 * (np.cos(pitch)[:, None] * u + np.sin(pitch)[:, None] * [0, 0, 1])
        return yaw, pitch, elbow_bend, s, elbow, wrist, u

    def measure(self, motion: Motion, stamps: np.ndarray, finger_normal: np.ndarray):
        """position, velocity, effort, each (n, 23), as the joint driver reports them."""
        k = self.knobs
        palm = motion.at(stamps, "hand")
        yaw, pitch, bend, s, elbow, wrist, u = self._kinematics(palm)
        n = len(stamps)
        wrist_pitch = -(pitch - bend) + (-np.pi / 2 if self.container.grasp == "top" else 0.0)
        closure = motion.at(stamps, "closure")
        fingers = self.finger_angles(closure, motion.at(stamps, "normal"))
        pos = np.zeros((n, len(JOINT_NAMES)))
        pos[:, 0], pos[:, 1], pos[:, 3] = yaw, pitch, bend
        pos[:, 2], pos[:, 4], pos[:, 7] = self.roll
        pos[:, 5], pos[:, 6] = wrist_pitch, -yaw * 0.3
        pos[:, 8:] = fingers
        dt = np.gradient(stamps)
        vel = np.gradient(pos, axis=0) / dt[:, None]

        # Forces on the arm: each link's weight, the hand and the payload with its inertia.
        acc = motion.at(stamps, "acc")
        payload = motion.at(stamps, "load")  # hand -> container force
        com = motion.at(stamps, "container") + [0, 0, self.container.height / 2]
        hand_f = k.hand_kg * (acc * motion.at(stamps, "carried")[:, None] + [0, 0, G])
        bodies = [
            ((s + elbow) / 2, np.tile([0, 0, k.upper_arm_kg * G], (n, 1))),
            ((elbow + wrist) / 2, np.tile([0, 0, k.forearm_kg * G], (n, 1))),
            (palm, hand_f),
            (com, payload),
        ]
        axis = np.cross(np.array([0.0, 0.0, 1.0]), u)  # shoulder/elbow pitch axis

        def torque(joint: np.ndarray, about: np.ndarray, parts) -> np.ndarray:
            return sum(np.einsum("ij,ij->i", np.cross(p - joint, f), about) for p, f in parts)

        eff = np.zeros_like(pos)
        eff[:, 0] = torque(s, np.tile([0, 0, 1.0], (n, 1)), bodies[2:])
        eff[:, 1] = -torque(s, axis, bodies)
        eff[:, 3] = -torque(elbow, axis, bodies[1:])
        eff[:, 5] = -torque(wrist, axis, bodies[3:])
        eff[:, 6] = torque(wrist, np.tile([0, 0, 1.0], (n, 1)), bodies[3:])
        eff[:, 8:] = k.finger_effort_per_n * np.repeat(finger_normal, 3, axis=1)
        eff += self.friction * np.tanh(vel / 0.02) + k.viscous_nms * vel

        rng = np.random.default_rng(self.noise_seed)
        noise_sd = np.r_[np.full(8, k.effort_noise_sd), np.full(15, k.finger_effort_noise_sd)]
        eff = eff + self.offset + rng.normal(0, 1, eff.shape) * noise_sd
        pos_sd = np.r_[np.full(8, k.position_noise_rad), np.full(15, k.finger_position_noise_rad)]
        pos = pos + rng.normal(0, 1, pos.shape) * pos_sd
        vel = vel + rng.normal(0, k.velocity_noise_rads, vel.shape)
        return pos, vel, eff
