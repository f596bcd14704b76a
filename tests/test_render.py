import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.frames import R_from_euler, ned_to_cam
from companion.types import CameraModel, Pose, camera_preset
from sitl.drones import DRONE_MODELS, DroneInstance
from sitl.render import DepthRenderer, RenderedFrame
from sitl.scenario import default_scene
from sitl.scene import Box, Cylinder, Disc, Ground, Sphere

CAM = camera_preset("zed-vga")
LEVEL = Pose(0, np.array([0.0, 0.0, -10.0]), np.eye(3))  # 10 m up, looking north


@pytest.fixture(scope="module")
def renderer() -> DepthRenderer:
    return DepthRenderer(CAM)


def _project(cam: CameraModel, pose: Pose, p_ned) -> tuple[float, float, float]:
    x, y, z = ned_to_cam(cam, pose, np.asarray(p_ned, float))
    return cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy, z


def test_output_types(renderer):
    f = renderer.render(default_scene(), LEVEL, [DroneInstance("quad", [8.0, 0.0, -10.0], np.eye(3))])
    assert isinstance(f, RenderedFrame)
    assert f.depth_m.shape == (376, 672) and f.depth_m.dtype == np.float32
    assert f.seg.dtype == np.uint16 and f.textureless.dtype == bool
    assert len(f.drones) == 1 and f.drones[0].model == "quad"


@pytest.mark.parametrize("cam_name", ["zed-vga", "zed-hd720", "d435"])
def test_sphere_centre_pixel_has_pinhole_depth(cam_name):
    cam = camera_preset(cam_name)
    pose = Pose(0, np.array([1.0, 2.0, -5.0]), R_from_euler(0.2, -0.1, 0.7))
    p = np.array([1.0, 2.0, -5.0]) + pose.R_ned_body @ np.array([7.0, 0.8, -0.5])
    u, v, z = _project(cam, pose, p)
    f = DepthRenderer(cam).render([Sphere(tuple(p), 0.5)], pose)
    ui, vi = int(round(u)), int(round(v))
    # the ray through pixel (ui, vi) passes within a pixel of the centre: depth ~ Z - r
    assert f.depth_m[vi, ui] == pytest.approx(z - 0.5, abs=0.01)
    ys, xs = np.nonzero(np.isfinite(f.depth_m))
    assert abs(xs.mean() - u) < 0.5 and abs(ys.mean() - v) < 0.5
    # apparent radius ~ f r / sqrt(z^2 - r^2)
    assert np.sqrt(xs.size / np.pi) == pytest.approx(cam.fx * 0.5 / np.sqrt(z * z - 0.25), rel=0.03)


def test_ground_depth_at_a_known_pixel(renderer):
    f = renderer.render([Ground(0.0)], LEVEL)
    for dv in (20, 50, 150):
        v = int(CAM.cy) + dv
        # level camera at height h: Z = h fy / (v - cy), the same in every column
        np.testing.assert_allclose(f.depth_m[v, [0, 336, 671]], 10.0 * CAM.fy / dv, rtol=1e-5)
    assert np.all(np.isinf(f.depth_m[: int(CAM.cy) + 1]))  # horizon and sky


def test_ground_with_tilted_camera_matches_ray_formula():
    cam = camera_preset("d435")
    pose = Pose(0, np.array([3.0, -1.0, -4.0]), R_from_euler(0.3, -0.4, 2.0))
    f = DepthRenderer(cam).render([Ground(-0.5)], pose)
    R = pose.R_ned_body @ cam.R_body_cam
    for u, v in [(10, 470), (424, 240), (800, 300), (100, 50)]:
        d = R @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        t = (-0.5 - pose.p_ned_m[2]) / d[2]
        expected = t if t > 0 else np.inf
        assert f.depth_m[v, u] == pytest.approx(expected, rel=1e-4)


def test_camera_mount_offset_and_tilt():
    cam = CAM.with_mount(R_from_euler(0.0, -0.3, 0.0) @ CAM.R_body_cam, np.array([0.2, 0.0, 0.1]))
    p = np.array([6.0, 0.5, -8.0])
    u, v, z = _project(cam, LEVEL, p)
    f = DepthRenderer(cam).render([Sphere(tuple(p), 0.3)], LEVEL)
    assert f.depth_m[int(round(v)), int(round(u))] == pytest.approx(z - 0.3, abs=0.01)


def test_box_front_face_depth_and_texture_flag(renderer):
    box = Box((12.0, 0.0, -10.0), (2.0, 4.0, 4.0), textured=False)
    f = renderer.render([box], LEVEL)
    assert f.depth_m[188, 336] == pytest.approx(11.0, rel=1e-5)  # face is a plane at Z = 11
    assert f.depth_m[188 + 60, 336 + 60] == pytest.approx(11.0, rel=1e-5)
    hit = np.isfinite(f.depth_m)
    assert np.array_equal(f.textureless, hit)
    # the face spans E in [-2, 2] at Z = 11: u = cx +- fx * 2 / 11
    cols = np.flatnonzero(hit.any(axis=0))
    assert cols[0] == pytest.approx(CAM.cx - CAM.fx * 2 / 11, abs=1)
    assert cols[-1] == pytest.approx(CAM.cx + CAM.fx * 2 / 11, abs=1)


def test_yawed_box_corner_is_nearest(renderer):
    box = Box((12.0, 0.0, -10.0), (2.0, 2.0, 2.0), yaw_rad=np.pi / 4)
    f = renderer.render([box], LEVEL)
    assert np.nanmin(np.where(np.isfinite(f.depth_m), f.depth_m, np.nan)) == pytest.approx(
        12.0 - np.sqrt(2.0), abs=0.02)


def test_camera_inside_box_sees_walls(renderer):
    f = renderer.render([Box((0.0, 0.0, -10.0), (10.0, 10.0, 10.0))], LEVEL)
    assert np.all(np.isfinite(f.depth_m))
    assert f.depth_m[188, 336] == pytest.approx(5.0, rel=1e-5)


def test_vertical_pole_and_caps(renderer):
    pole = Cylinder((10.0, 0.0, 0.0), (0.0, 0.0, -1.0), 0.25, 12.0)
    f = renderer.render([pole], LEVEL)
    assert f.depth_m[188, 336] == pytest.approx(9.75, abs=1e-3)
    # seen from above (camera at 10 m, pole top at 8 m) its top cap is a disc at height 8 m
    down = Pose(0, np.array([10.0, 0.0, -14.0]), R_from_euler(0.0, -np.pi / 2, 0.0))
    f = renderer.render([Cylinder((10.0, 0.0, 0.0), (0.0, 0.0, -1.0), 0.5, 8.0)], down)
    assert f.depth_m[188, 336] == pytest.approx(6.0, abs=1e-3)


def test_open_tube_shows_what_is_inside(renderer):
    down = Pose(0, np.array([0.0, 0.0, -5.0]), R_from_euler(0.0, -np.pi / 2, 0.0))
    ring = Cylinder((0.0, 0.0, -1.0), (0.0, 0.0, -1.0), 1.0, 0.2, capped=False)
    f = renderer.render([Ground(0.0), ring], down)
    assert f.depth_m[188, 336] == pytest.approx(5.0, rel=1e-5)  # the ground through the hole
    capped = renderer.render([Ground(0.0), Cylinder((0.0, 0.0, -1.0), (0.0, 0.0, -1.0), 1.0, 0.2)], down)
    assert capped.depth_m[188, 336] == pytest.approx(3.8, rel=1e-5)


def test_disc_edge_on_and_face_on(renderer):
    face = renderer.render([Disc((8.0, 0.0, -10.0), (1.0, 0.0, 0.0), 0.5)], LEVEL)
    assert face.depth_m[188, 336] == pytest.approx(8.0, rel=1e-5)
    assert np.sqrt(np.isfinite(face.depth_m).sum() / np.pi) == pytest.approx(CAM.fx * 0.5 / 8, rel=0.05)


def test_drone_appears_at_its_projection_with_its_depth(renderer):
    p = np.array([6.0, 1.0, -10.5])
    f = renderer.render([], LEVEL, [DroneInstance("quad", p, np.eye(3))])
    u, v, z = _project(CAM, LEVEL, p)
    t = f.drones[0]
    np.testing.assert_allclose(t.center_cam_m, [1.0, -0.5, 6.0])
    x0, y0, x1, y1 = t.bbox
    assert x0 <= u < x1 and y0 <= v < y1
    # 0.52 m wide hull at 6 m
    assert x1 - x0 == pytest.approx(CAM.fx * 0.52 / 6.0, abs=3)
    assert t.visible_px == np.count_nonzero(f.seg == 1) and t.occluded_fraction == 0.0
    d = f.depth_m[f.seg == 1]
    assert d.min() > 6.0 - 0.3 and d.max() < 6.0 + 0.3
    assert f.seg[int(round(v)), int(round(u))] == 1


def test_seg_ids_follow_drone_order_and_nearer_drone_wins(renderer):
    drones = [DroneInstance("hex", [10.0, 0.0, -10.0], np.eye(3)),
              DroneInstance("quad", [5.0, 0.0, -10.0], np.eye(3)),
              DroneInstance("fpv", [6.0, -2.0, -10.0], np.eye(3))]
    f = renderer.render([], LEVEL, drones)
    assert set(np.unique(f.seg)) == {0, 1, 2, 3}
    assert f.seg[188, 336] == 2  # the quad at 5 m hides the hex centre behind it
    assert f.drones[0].occluded_fraction > 0.1
    assert [t.model for t in f.drones] == ["hex", "quad", "fpv"]
    assert f.drones[2].center_cam_m[0] < 0 and f.drones[2].bbox[2] < 336
    for k, t in enumerate(f.drones, start=1):
        assert t.visible_px == np.count_nonzero(f.seg == k)


def test_bbox_covers_only_visible_pixels_behind_an_occluder(renderer):
    drone = DroneInstance("hex", [10.0, 0.0, -10.0], np.eye(3))
    free = renderer.render([], LEVEL, [drone]).drones[0]
    # a box at 6 m covering E < 0 hides the left half of the drone
    wall = Box((6.0, -2.0, -10.0), (0.2, 4.0, 4.0))
    f = renderer.render([wall], LEVEL, [drone])
    t = f.drones[0]
    # the wall's edge E = 0 projects onto column cx: nothing of the drone left of it shows
    assert t.bbox[0] >= int(CAM.cx) > free.bbox[0] and t.bbox[2] == free.bbox[2]
    assert t.bbox[1] >= free.bbox[1] and t.bbox[3] <= free.bbox[3]
    assert 0.3 < t.occluded_fraction < 0.7
    assert t.visible_px == pytest.approx(free.visible_px * (1 - t.occluded_fraction), abs=1)
    assert np.all(f.depth_m[f.seg == 1] > 9.0)
    hidden = renderer.render([Box((6.0, 0.0, -10.0), (0.2, 6.0, 6.0))], LEVEL, [drone]).drones[0]
    assert hidden.bbox is None and hidden.visible_px == 0 and hidden.occluded_fraction == 1.0


def test_drone_behind_camera_is_not_drawn(renderer):
    f = renderer.render([], LEVEL, [DroneInstance("octo", [-4.0, 0.0, -10.0], np.eye(3))])
    t = f.drones[0]
    assert t.bbox is None and t.visible_px == 0 and t.occluded_fraction == 0.0
    assert not f.seg.any() and np.all(np.isinf(f.depth_m))
    assert t.center_cam_m[2] == pytest.approx(-4.0)


def test_drone_partly_outside_the_frame(renderer):
    # at 4 m the half-width of the view is 4 * 336 / 350.4 = 3.84 m; put the centre on the edge
    f = renderer.render([], LEVEL, [DroneInstance("hex", [4.0, 3.84, -10.0], np.eye(3))])
    t = f.drones[0]
    assert t.bbox is not None and t.bbox[2] == CAM.width
    assert t.occluded_fraction == 0.0  # leaving the image is not occlusion
    # the same rays, with the image extended to the right, see the rest of the drone
    from dataclasses import replace
    wide = DepthRenderer(replace(CAM, width=CAM.width + 200)).render(
        [], LEVEL, [DroneInstance("hex", [4.0, 3.84, -10.0], np.eye(3))])
    assert np.array_equal(wide.seg[:, :CAM.width], f.seg)
    assert 0.3 < t.visible_px / wide.drones[0].visible_px < 0.7


def test_straddling_the_near_plane_is_clipped_not_dropped(renderer):
    # a long wire passing beside and behind the camera must still be drawn in front of it
    wire = Cylinder((-20.0, 1.0, -10.0), (1.0, 0.0, 0.0), 0.05, 40.0)
    f = renderer.render([wire], LEVEL)
    assert np.isfinite(f.depth_m).sum() > 100
    assert np.isfinite(f.depth_m[:, 336 + 5:]).sum() == np.isfinite(f.depth_m).sum()


def test_distractors_are_not_drones(renderer):
    f = renderer.render([], LEVEL, distractors=[Sphere((6.0, 0.0, -10.0), 0.3)])
    assert np.isfinite(f.depth_m).any() and not f.seg.any()


def test_bad_input_is_rejected(renderer):
    with pytest.raises(ValueError):
        renderer.render([], Pose(0, np.array([np.nan, 0, 0]), np.eye(3)))
    with pytest.raises(TypeError):
        renderer.render(["not a primitive"], LEVEL)
    with pytest.raises(ValueError):
        DepthRenderer(CameraModel("bad", 0, 10, 1.0, 1.0, 0.0, 0.0, 0.1))


def test_scene_cache_is_by_value(renderer):
    scene = default_scene(np.random.default_rng(3))
    a = renderer.render(scene, LEVEL)
    b = renderer.render(list(scene), LEVEL)
    assert np.array_equal(a.depth_m, b.depth_m)


_RENDERERS: dict[str, DepthRenderer] = {}


@given(roll=st.floats(-np.pi, np.pi), pitch=st.floats(-1.5, 1.5), yaw=st.floats(-np.pi, np.pi),
       alt=st.floats(0.5, 60.0), offs=st.lists(st.tuples(st.floats(-30, 30), st.floats(-30, 30),
                                                           st.floats(-30, 30)), max_size=3),
       models=st.lists(st.sampled_from(DRONE_MODELS), min_size=3, max_size=3),
       cam_name=st.sampled_from(["zed-vga", "zed-hd720", "d435"]))
@settings(max_examples=25, deadline=None)
def test_random_poses_give_valid_frames(roll, pitch, yaw, alt, offs, models, cam_name):
    cam = camera_preset(cam_name)
    renderer = _RENDERERS.setdefault(cam_name, DepthRenderer(cam))
    pose = Pose(0, np.array([10.0, 0.0, -alt]), R_from_euler(roll, pitch, yaw))
    drones = [DroneInstance(m, pose.p_ned_m + np.array(o), R_from_euler(o[0] / 10, o[1] / 20, o[2]))
              for m, o in zip(models, offs, strict=False)]
    f = renderer.render(default_scene(), pose, drones)
    d = f.depth_m
    assert d.dtype == np.float32 and not np.isnan(d).any()
    assert np.all(d[np.isfinite(d)] > 0) and np.all(np.isposinf(d[~np.isfinite(d)]))
    assert f.seg.max() <= len(drones)
    for k, t in enumerate(f.drones, start=1):
        assert t.visible_px == np.count_nonzero(f.seg == k)
        assert 0.0 <= t.occluded_fraction <= 1.0
        if t.bbox is not None:
            x0, y0, x1, y1 = t.bbox
            assert 0 <= x0 < x1 <= cam.width and 0 <= y0 < y1 <= cam.height
            assert np.count_nonzero(f.seg[y0:y1, x0:x1] == k) == t.visible_px


@pytest.mark.parametrize("seed", range(3))
def test_batched_and_one_by_one_intersection_agree(monkeypatch, seed):
    import sitl.render as render_mod

    rng = np.random.default_rng(seed)
    cam = CAM.scaled(168, 94)
    pose = Pose(0, np.array([0.0, 0.0, -6.0]), R_from_euler(*rng.uniform(-0.3, 0.3, 3)))
    drones = [DroneInstance(m, [rng.uniform(2, 10), rng.uniform(-2, 2), -6 + rng.uniform(-1, 1)],
                            R_from_euler(*rng.uniform(-0.5, 0.5, 3))) for m in DRONE_MODELS]
    frames = []
    for overhead in (0, 10**9):  # never batch, always batch
        monkeypatch.setattr(render_mod, "_BATCH_OVERHEAD_PX", overhead)
        frames.append(DepthRenderer(cam).render(default_scene(), pose, drones))
    a, b = frames
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.seg, b.seg)
    for x, y in zip(a.drones, b.drones, strict=True):
        assert (x.bbox, x.visible_px, x.occluded_fraction) == (y.bbox, y.visible_px, y.occluded_fraction)
    assert sum(x.visible_px for x in a.drones) > 100


def test_unhashable_primitives_still_render(renderer):
    f = renderer.render([Sphere(np.array([6.0, 0.0, -10.0]), 0.5)], LEVEL)
    assert f.depth_m[188, 336] == pytest.approx(5.5, abs=1e-3)


def _cylinder_ref(cam: CameraModel, base_cam, axis_cam, r, length) -> np.ndarray:
    """float64 reference: depth of the open lateral surface of a cylinder, per pixel."""
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], axis=-1)
    a = np.asarray(axis_cam, float) / np.linalg.norm(axis_cam)
    w = -np.asarray(base_cam, float)
    dp = d - (d @ a)[..., None] * a
    wp = w - (w @ a) * a
    A, B, C = (dp * dp).sum(-1), dp @ wp, wp @ wp - r * r
    disc = B * B - A * C
    t = (-B - np.sqrt(np.where(disc >= 0, disc, np.nan))) / A
    s = w @ a + t * (d @ a)
    return np.where((t > 0) & (s >= 0) & (s <= length), t, np.inf)


@pytest.mark.parametrize("z, radius", [(3.0, 0.005), (20.0, 0.02), (60.0, 0.05), (90.0, 0.1)])
def test_thin_far_cylinders_match_a_float64_reference(renderer, z, radius):
    # a horizontal wire across the view, slightly tilted, seen from the side (no caps in view)
    base_cam = np.array([-0.4 * z, -0.02 * z, z])
    axis_cam = np.array([1.0, 0.03, 0.1])
    R_nc = LEVEL.R_ned_body @ CAM.R_body_cam
    base_ned = R_nc @ base_cam + LEVEL.p_ned_m
    axis_ned = R_nc @ (axis_cam / np.linalg.norm(axis_cam))
    wire = Cylinder(tuple(base_ned), tuple(axis_ned), radius, 0.8 * z)
    f = renderer.render([wire], LEVEL)
    ref = _cylinder_ref(CAM, base_cam, axis_cam, radius, 0.8 * z)
    hit, ref_hit = np.isfinite(f.depth_m), np.isfinite(ref)
    assert ref_hit.sum() > 50
    # only rays grazing the silhouette may disagree
    assert (hit != ref_hit).sum() <= 0.02 * ref_hit.sum() + 2
    both = hit & ref_hit
    np.testing.assert_allclose(f.depth_m[both], ref[both], rtol=1e-3)


@pytest.mark.parametrize("z, radius", [(2.0, 0.3), (25.0, 0.1), (80.0, 0.3)])
def test_small_far_spheres_match_a_float64_reference(renderer, z, radius):
    c_cam = np.array([0.1 * z, -0.05 * z, z])
    c_ned = LEVEL.R_ned_body @ CAM.R_body_cam @ c_cam + LEVEL.p_ned_m
    f = renderer.render([Sphere(tuple(c_ned), radius)], LEVEL)
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    d = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(u.shape)], axis=-1)
    dd, b = (d * d).sum(-1), d @ c_cam
    disc = b * b - dd * (c_cam @ c_cam - radius ** 2)
    ref = np.where(disc >= 0, (b - np.sqrt(np.abs(disc))) / dd, np.inf)
    hit, ref_hit = np.isfinite(f.depth_m), np.isfinite(ref)
    assert ref_hit.sum() >= 3
    assert (hit != ref_hit).sum() <= 0.03 * ref_hit.sum() + 1
    both = hit & ref_hit
    np.testing.assert_allclose(f.depth_m[both], ref[both], rtol=1e-3)


@given(roll=st.floats(-np.pi, np.pi), pitch=st.floats(-1.5, 1.5), yaw=st.floats(-np.pi, np.pi),
       d=st.floats(-50.0, 5.0).filter(lambda x: abs(x) > 1e-3))
@settings(max_examples=30, deadline=None)
def test_ground_everywhere_matches_the_plane_formula(roll, pitch, yaw, d):
    cam = CAM.scaled(96, 54)
    pose = Pose(0, np.array([0.0, 0.0, d]), R_from_euler(roll, pitch, yaw))
    f = _RENDERERS.setdefault("small", DepthRenderer(cam)).render([Ground(0.0)], pose)
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], axis=-1)
    down = rays @ (pose.R_ned_body @ cam.R_body_cam)[2]
    with np.errstate(divide="ignore"):
        t = -d / down
    ref = np.where(t > 1e-3, t, np.inf)
    grazing = np.abs(down) < 1e-3  # rays along the horizon: float32 may round either way
    np.testing.assert_allclose(f.depth_m[~grazing], ref[~grazing], rtol=1e-4)


def test_rotor_discs_are_textureless_drone_pixels(renderer):
    down = Pose(0, np.array([0.0, 0.0, -12.0]), R_from_euler(0.0, -np.pi / 2, 0.0))
    f = renderer.render([], down, [DroneInstance("quad", [0.0, 0.0, -10.0], np.eye(3))])
    # looking straight down with body x forward: the image x axis is east, image y is south
    r = 0.19 / np.sqrt(2)  # rotor centre (N, E) = (r, r)
    z = 2.0 - 0.01 - 0.03 - 0.005
    u, v = CAM.cx + CAM.fx * r / z, CAM.cy - CAM.fy * r / z
    assert f.seg[int(round(v)), int(round(u))] == 1 and f.textureless[int(round(v)), int(round(u))]
    assert f.seg[188, 336] == 1 and not f.textureless[188, 336]  # the body shell
    assert f.textureless[f.seg == 0].sum() == 0
