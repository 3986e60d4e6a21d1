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
    friction_nm: tuple[float, float]  # Coulomb friction per joint
    viscous_nms: float
    effort_noise_sd: float  # motor-current noise, N m
    effort_offset_sd: float  # calibration offset per joint, the same in every recording
    effort_episode_offset_sd: float  # drift per episode, N m
    position_noise_rad: float
    velocity_noise_rads: float
    finger_effort_per_n: float  # finger motor effort per newton of grip
    finger_effort_noise_sd: float


class Arm:
    def __init__(
        self,
        rng: np.random.Generator,
        container: Container,
        knobs: ArmKnobs,
        hardware: np.random.Generator,
    ) -> None:
        k = knobs
        self.knobs, self.container = k, container
        n = len(JOINT_NAMES)
        self.friction = rng.uniform(*k.friction_nm, n)
        # Motor calibration offsets belong to the robot; episodes add thermal drift.
        self.offset = hardware.normal(0, k.effort_offset_sd, n) + rng.normal(
            0, k.effort_episode_offset_sd, n
        )
        self.roll = rng.normal(0, 0.1, 3)  # upper-arm, forearm, wrist roll habits
        self.noise_seed = int(rng.integers(2**31))
        # Fingers close until they meet the container; a finger that misses it closes fully.
        self.closed_angle = np.array([0.5, 0.7, 0.5]) * (0.066 / container.grip_width) ** 0.5
        self.free_angle = np.array([1.2, 1.5, 1.1])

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
        fingers = np.where(
            np.repeat(finger_normal.mean(0) > 0.05, 3)[None, :] | (closure[:, None] < 0.6),
            np.tile(self.closed_angle, 5),
            np.tile(self.free_angle, 5),
        )
        pos = np.zeros((n, len(JOINT_NAMES)))
        pos[:, 0], pos[:, 1], pos[:, 3] = yaw, pitch, bend
        pos[:, 2], pos[:, 4], pos[:, 7] = self.roll
        pos[:, 5], pos[:, 6] = wrist_pitch, -yaw * 0.3
        pos[:, 8:] = closure[:, None] * fingers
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
        pos = pos + rng.normal(0, k.position_noise_rad, pos.shape)
        vel = vel + rng.normal(0, k.velocity_noise_rads, vel.shape)
        return pos, vel, eff
