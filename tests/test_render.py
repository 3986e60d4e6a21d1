"""The fish-eye camera model and the scene renderer."""

from __future__ import annotations

import functools
from dataclasses import replace

import cv2
import numpy as np
import pytest

from conftest import compose_config
from fillsense.simulate.camera import FisheyeCamera
from fillsense.simulate.render import ContainerLook, FrameState, RendererKnobs, SceneRenderer

CAM = FisheyeCamera(**{**compose_config("simulate")["camera"], "width": 640, "height": 360})
LOOKS = {
    "bottle": ContainerLook("bottle", (0.033, 0.033, 0.21), 0.5, 0.003),
    "can": ContainerLook("can", (0.033, 0.033, 0.101), 0.0, 0.003),
    "spam": ContainerLook("spam", (0.05, 0.097, 0.082), 0.0, 0.003),
}
HAND_AWAY = (0.30, -0.40, 0.25)  # where the motion starts, out of the container's way


@functools.cache
def _shipped_knobs() -> RendererKnobs:
    return RendererKnobs(**compose_config("simulate")["vision"]["renderer"])


def make_renderer(seed: int, **changes) -> SceneRenderer:
    """A renderer with the knobs of conf/simulate.yaml, but for ``changes``."""
    return SceneRenderer(camera=CAM, seed=seed, knobs=replace(_shipped_knobs(), **changes))


def make_state(
    kind: str,
    pos=(0.55, -0.15, 0.0),
    closure: float = 1.0,
    vis: float = 1.0,
    hand: tuple[float, float, float] | None = None,
) -> FrameState:
    """The grasp the motion planner makes: side grasps on the line from the arm, top grasps
    2 cm above the box."""
    look = LOOKS[kind]
    p = np.asarray(pos, float)
    if kind == "spam":
        grasp, height = "top", 0.8 * look.size[2]
        palm = p + (0.0, 0.0, look.size[2] + 0.02)
    else:
        grasp, height = "side", 0.4 * look.size[2]
        yaw = np.arctan2(p[1] + 0.4, p[0])
        r = look.size[0] + 0.015
        palm = p + (-r * np.cos(yaw), -r * np.sin(yaw), height)
    return FrameState(
        container_pos=tuple(p),
        container_yaw=0.4,
        container_tilt=(0.02, -0.03),
        liquid_tilt=(0.04, 0.06),
        hand_pos=tuple(hand or palm),
        hand_closure=closure,
        grasp=grasp,
        grasp_height=height,
        gripping=closure > 0.8,
        light_gain=1.0,
        light_tint=(1.0, 1.0, 1.0),
        water_line_visibility=vis,
    )


@pytest.fixture(scope="module")
def renderer() -> SceneRenderer:
    return make_renderer(7)


@pytest.fixture(scope="module")
def clean() -> SceneRenderer:
    """No sensor noise: pixel comparisons between frames."""
    return make_renderer(7, noise_sigma=0.0)


# ------------------------------------------------------------------------ camera


@pytest.mark.parametrize(
    "hfov, distortion", [(110.0, (-0.02, 0.003, 0.0, 0.0)), (90.0, (0.05, -0.01, 0.002, -0.0005))]
)
def test_projection_matches_opencv_fisheye(hfov, distortion):
    cam = replace(CAM, hfov_deg=hfov, distortion=distortion)
    pts = np.random.default_rng(0).uniform((0.2, -0.8, -0.2), (1.5, 0.8, 0.6), (3000, 3))
    uv, front = cam.project(pts)
    seen = front & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 360)
    ref, _ = cv2.fisheye.projectPoints(
        pts[seen].reshape(1, -1, 3), cam.rvec, cam.tvec, cam.camera_matrix, np.array(distortion)
    )
    assert seen.sum() > 500
    assert np.abs(ref[0] - uv[seen]).max() < 0.5


def test_optical_axis_centre_edges_and_behind():
    look = np.subtract(CAM.look_at, CAM.position)
    look /= np.linalg.norm(look)
    uv, front = CAM.project(np.asarray(CAM.position) + np.outer([0.3, 0.7, 2.0], look))
    assert front.all() and np.allclose(uv, CAM.center, atol=1e-9)
    # the horizontal half field of view lands on the left and right image edges
    half = np.radians(CAM.hfov_deg) / 2
    sideways = np.array([[np.sin(half), 0, np.cos(half)], [-np.sin(half), 0, np.cos(half)]])
    uv, _ = CAM.project(np.asarray(CAM.position) + sideways @ CAM.rotation)
    assert np.allclose(uv[:, 0], [CAM.width - 0.5, -0.5]) and np.allclose(uv[:, 1], CAM.center[1])
    behind = np.asarray(CAM.position) - np.outer([0.1, 1.0], look) + (0.0, 0.3, 0.0)
    assert not CAM.project(behind)[1].any()


def test_rays_invert_the_projection():
    uv = np.random.default_rng(1).uniform((0, 0), (640, 360), (500, 2))
    back, front = CAM.project(np.asarray(CAM.position) + 0.8 * CAM.rays(uv))
    assert front.all() and np.abs(back - uv).max() < 1e-6


# ------------------------------------------------------------------------ renderer

PLACES = {  # base centre, world
    "on_table": (0.55, -0.15, 0.0),
    "lifted": (0.58, -0.10, 0.2),
    "near_camera": (0.27, -0.10, 0.0),
    "right_edge": (0.42, -0.80, 0.1),
    "cut_at_top": (0.60, -0.15, 0.42),
}


@pytest.mark.parametrize("kind", sorted(LOOKS))
@pytest.mark.parametrize("place", sorted(PLACES))
def test_bbox_covers_the_mask(renderer, kind, place):
    out = renderer.render(LOOKS[kind], make_state(kind, PLACES[place]), with_mask=True)
    assert out.image.shape == (360, 640, 3) and out.image.dtype == np.uint8
    ys, xs = np.nonzero(out.mask)
    assert xs.size > 100
    x, y, w, h = out.bbox
    assert x >= 0 and y >= 0 and x + w <= 640 and y + h <= 360
    # covers every pixel [c, c + 1) of the silhouette, and is not much larger
    assert x <= xs.min() and xs.max() + 1 <= x + w and y <= ys.min() and ys.max() + 1 <= y + h
    assert xs.min() - x <= 2 and x + w - xs.max() - 1 <= 2
    assert ys.min() - y <= 2 and y + h - ys.max() - 1 <= 2
    if place == "cut_at_top":
        assert y == 0


@pytest.mark.parametrize("pos", [(0.55, -3.0, 0.0), (-0.5, 0.0, 0.3), (0.5, 0.9, 0.1)])
def test_container_out_of_view_has_no_box(renderer, pos):
    out = renderer.render(LOOKS["can"], make_state("can", pos), with_mask=True)
    assert out.bbox is None and not out.mask.any()


def test_same_seed_same_images_other_seed_other_background():
    state = make_state("bottle", PLACES["lifted"])
    a, b = (make_renderer(3) for _ in range(2))
    first = [r.render(LOOKS["bottle"], state).image for r in (a, b)]
    second = [r.render(LOOKS["bottle"], state).image for r in (a, b)]
    assert np.array_equal(*first) and np.array_equal(*second)
    assert not np.array_equal(first[0], second[0])  # the sensor noise moves on
    other = make_renderer(4).render(LOOKS["bottle"], state).image
    assert np.abs(other.astype(int) - first[0]).mean() > 5


def _water_line_window(state: FrameState, look: ContainerLook) -> tuple[slice, slice]:
    level = np.add(state.container_pos, (0.0, 0.0, look.fill_fraction * look.size[2]))
    ((u, v),) = CAM.project(level[None])[0]
    return slice(int(v) - 12, int(v) + 12), slice(int(u) - 15, int(u) + 15)


def test_water_line_shows_only_when_visible(clean):
    look = LOOKS["bottle"]
    shown, hidden = (make_state("bottle", closure=0.0, vis=v, hand=HAND_AWAY) for v in (1, 0))
    a = clean.render(look, shown, with_mask=True)
    b = clean.render(look, hidden).image
    rows, cols = _water_line_window(shown, look)
    diff = np.abs(a.image.astype(int) - b).max(axis=2)
    assert diff[rows, cols].max() > 40 and (diff[rows, cols] > 10).sum() > 30
    assert not diff[a.mask == 0].any()  # only the bottle changes


def test_can_fill_does_not_show():
    state = make_state("can", PLACES["lifted"])
    images = [
        make_renderer(5).render(ContainerLook("can", (0.033, 0.033, 0.101), fill, 0.0), state).image
        for fill in (0.0, 0.9)
    ]
    assert np.array_equal(*images)


@pytest.mark.parametrize("kind", ["can", "spam"])
def test_grip_dent_changes_the_look_slightly(kind):
    """Amplified (dent_scale) so that it shows at 640x360 past the fingers."""
    r = make_renderer(7, noise_sigma=0.0, dent_scale=3.0)
    state = make_state(kind, PLACES["lifted"])
    dented = r.render(LOOKS[kind], state, with_mask=True)
    firm = r.render(ContainerLook(kind, LOOKS[kind].size, 0.0, 0.0), state, with_mask=True)
    changed = np.abs(dented.image.astype(int) - firm.image).max(axis=2) > 8
    assert changed.any() and changed.sum() < 0.2 * (firm.mask > 0).sum()


def test_closed_side_grasp_hides_part_of_the_container(clean):
    for kind in ("bottle", "can"):
        held = clean.render(LOOKS[kind], make_state(kind), with_mask=True)
        alone = clean.render(LOOKS[kind], make_state(kind, closure=0.0, hand=HAND_AWAY)).image
        img = held.image.astype(int)
        inside = held.mask > 0
        # the hand is dark grey: low saturation and value
        greyish = (img.max(axis=2) - img.min(axis=2) < 20) & (img.max(axis=2) < 140)
        covered = inside & greyish & (np.abs(img - alone).max(axis=2) > 20)
        assert covered.sum() > 0.1 * inside.sum(), kind
