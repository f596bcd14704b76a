"""SGBM depth from a rendered stereo pair (sitl.stereo_sgbm)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.frames import R_from_euler
from companion.frameset import iter_frames
from companion.types import Pose, camera_preset
from sitl.drones import DroneInstance
from sitl.scene import Box, Cylinder, Ground, Sphere
from sitl.stereo_sgbm import SgbmStereo

CAM = camera_preset("zed-vga")
FB = CAM.fx * CAM.baseline_m
LEVEL = Pose(0, np.array([0.0, 0.0, -2.0]), np.eye(3))
HALF = CAM.scaled(336, 188)  # walls and sky: half the pixels, the same behaviour
FB_HALF = HALF.fx * HALF.baseline_m
SMALL = CAM.scaled(224, 126)  # for tests of contracts rather than matching quality
CLEAN = dict(noise_dn=0.0, vignetting=0.0, exposure_jitter=0.0)


def _wall(z_m: float, textured: bool = True) -> Box:
    """A wall filling the view, its front face `z_m` ahead of the LEVEL camera."""
    return Box((z_m + 0.5, 0.0, -2.0), (1.0, 80.0, 80.0), textured=textured)


@pytest.fixture(scope="module")
def stereo() -> SgbmStereo:
    return SgbmStereo(CAM)


@pytest.fixture(scope="module")
def half() -> SgbmStereo:
    return SgbmStereo(HALF, num_disparities=32)


@pytest.mark.parametrize("z_m", [1.0, 3.0, 6.0])
def test_textured_wall_within_stereo_error(half, z_m):
    depth, left = half.depth((_wall(z_m),), LEVEL, rng=np.random.default_rng(1))
    assert np.all(left.depth_m == pytest.approx(z_m, rel=1e-4))
    sigma_z = z_m * z_m * 0.5 / FB_HALF  # SGBM's sub-pixel error, 0.5 px at the upper end
    good = np.abs(depth - z_m) <= sigma_z
    assert good.mean() > 0.9


def test_textureless_wall_is_mostly_holes(half):
    plain, _ = half.depth((_wall(4.0, textured=False),), LEVEL, rng=np.random.default_rng(2))
    textured, _ = half.depth((_wall(4.0),), LEVEL, rng=np.random.default_rng(2))
    assert np.count_nonzero(plain) < 0.4 * plain.size
    assert np.count_nonzero(textured) > 0.95 * textured.size


def test_sky_gives_no_depth(half):
    up = Pose(0, np.array([0.0, 0.0, -2.0]), R_from_euler(0.0, 0.6, 0.0))  # horizon low
    depth, left = half.depth((Ground(0.0),), up, rng=np.random.default_rng(3))
    sky = np.isinf(left.depth_m)
    assert sky.mean() > 0.5
    assert np.count_nonzero(depth[sky]) <= 0.005 * sky.sum()


@pytest.mark.parametrize("z_m", [3.0, 5.0, 8.0])
def test_drone_before_textured_background_has_its_depth(stereo, z_m):
    rng = np.random.default_rng(4)
    drone = DroneInstance("quad", np.array([z_m, 0.3, -2.1]), R_from_euler(0.1, 0.05, 0.7))
    scene = (Ground(0.0), _wall(30.0))
    depth, left = stereo.depth(scene, LEVEL, [drone], rng=rng)
    mine = left.seg == 1
    z_true = left.drones[0].center_cam_m[2]
    assert mine.sum() > 50
    tol = 0.3 + 2 * z_true * z_true * 0.5 / FB  # the drone's own depth extent + 2 sigma
    assert np.mean(np.abs(depth[mine] - z_true) <= tol) > 0.6


def test_pair_sees_one_solid_texture():
    """A wall at an integer disparity shows the same intensities shifted by exactly it."""
    stereo = SgbmStereo(HALF, num_disparities=32, **CLEAN)
    d_px = 10
    pair = stereo.render((_wall(FB_HALF / d_px),), LEVEL)
    img_l, img_r = (im.astype(float) for im in stereo.images(pair, np.random.default_rng(5)))
    assert img_l.shape == (HALF.height, HALF.width + stereo.pad)

    def mismatch(shift: int) -> float:
        return float(np.mean(np.abs(img_l[:, 50:-20] - img_r[:, 50 - shift:-20 - shift])))

    assert mismatch(d_px) < 1.0
    assert mismatch(d_px - 1) > 3 * mismatch(d_px) + 1.0
    assert mismatch(d_px + 1) > 3 * mismatch(d_px) + 1.0


def test_textureless_surface_is_flat_in_the_images():
    stereo = SgbmStereo(HALF, num_disparities=32, **CLEAN)
    pair = stereo.render((_wall(3.0, textured=False),), LEVEL)
    img_l, _ = stereo.images(pair, np.random.default_rng(6))
    assert img_l.std() < 1.0


def test_left_band_covered_by_padding():
    scene = (_wall(3.0),)
    padded, _ = SgbmStereo(HALF, num_disparities=32).depth(scene, LEVEL, rng=np.random.default_rng(7))
    bare, _ = SgbmStereo(HALF, num_disparities=32, pad_left=False).depth(scene, LEVEL,
                                                                         rng=np.random.default_rng(7))
    assert np.count_nonzero(bare[:, :30]) == 0  # no match for columns inside the search range
    assert np.count_nonzero(padded[:, :30]) > 0.9 * padded[:, :30].size


def test_deterministic_per_seed():
    stereo = SgbmStereo(SMALL, num_disparities=32)
    scene = (Ground(0.0), _wall(6.0), Sphere((4.0, 1.0, -2.0), 0.5))
    a, fa = stereo.depth(scene, LEVEL, rng=np.random.default_rng(8))
    b, fb = stereo.depth(scene, LEVEL, rng=np.random.default_rng(8))
    c, _ = stereo.depth(scene, LEVEL, rng=np.random.default_rng(9))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
    assert not np.array_equal(a, c)


def test_depth_from_disparity_drops_invalid_and_out_of_range(stereo):
    d = np.array([-1.0, 0.0, 0.5, FB / 10.0, FB / 0.1], np.float32)
    z = stereo.depth_from_disparity(d)
    np.testing.assert_allclose(z, [0.0, 0.0, 0.0, 10.0, 0.0], rtol=1e-6)
    assert z.dtype == np.float32


@pytest.mark.parametrize("kw", [dict(num_disparities=50), dict(num_disparities=0), dict(block_size=4),
                                dict(mode="bm"), dict(p1=40.0, p2=20.0), dict(texel_m=0.0),
                                dict(vignetting=1.0), dict(sky_texture=-0.1)])
def test_bad_settings_raise(kw):
    with pytest.raises(ValueError):
        SgbmStereo(SMALL, **kw)


def test_match_rejects_wrong_images():
    stereo = SgbmStereo(SMALL, num_disparities=16)
    good = np.zeros((SMALL.height, SMALL.width + 16), np.uint8)
    with pytest.raises(ValueError):
        stereo.match(good[:, :-1], good[:, :-1])
    with pytest.raises(ValueError):
        stereo.match(good.astype(np.float32), good)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), height=st.floats(0.5, 30.0), roll=st.floats(-0.6, 0.6),
       pitch=st.floats(-0.8, 0.8), yaw=st.floats(-3.2, 3.2), randomised=st.booleans())
def test_output_contract(seed, height, roll, pitch, yaw, randomised):
    rng = np.random.default_rng(seed)
    stereo = (SgbmStereo.randomised(SMALL, rng) if randomised
              else SgbmStereo(SMALL, num_disparities=32))
    pose = Pose(0, np.array([0.0, 0.0, -height]), R_from_euler(roll, pitch, yaw))
    scene = (Ground(0.0), Box((6.0, 2.0, -3.0), (2.0, 3.0, 6.0), 0.3, textured=bool(seed % 2)),
             Cylinder((3.0, -1.0, 0.0), (0.0, 0.0, -1.0), 0.2, 5.0))
    drone = DroneInstance("quad", np.array([4.0, 0.0, -height]), np.eye(3))
    depth, left = stereo.depth(scene, pose, [drone], rng=rng)
    assert depth.dtype == np.float32 and depth.shape == (SMALL.height, SMALL.width)
    assert np.all(np.isfinite(depth))
    valid = depth > 0
    assert np.all(depth[valid] >= np.float32(SMALL.min_depth_m))
    assert np.all(depth[valid] <= np.float32(SMALL.max_depth_m))
    assert left.depth_m.shape == depth.shape and len(left.drones) == 1


def test_dataset_make_with_sgbm_depth(tmp_path):
    from sitl.dataset import make_frameset

    out = make_frameset(tmp_path / "fs", frames=2, seed=3, camera=SMALL, progress=False,
                        depth_source="sgbm")
    frames = list(iter_frames(out))
    assert len(frames) == 2
    for f in frames:
        assert f.depth_m.shape == (SMALL.height, SMALL.width)
        assert np.all(np.isfinite(f.depth_m)) and np.count_nonzero(f.depth_m) > 0
        meta = json.loads((out / "frames" / f"{f.name}.json").read_text())
        assert meta["depth"] == "sgbm"
    with pytest.raises(ValueError, match="depth source"):
        make_frameset(tmp_path / "bad", frames=1, seed=3, camera=SMALL, progress=False,
                      depth_source="lidar")


def test_dataset_cli_depth_option(tmp_path, capsys):
    from companion.dataset_cli import main

    assert main(["make", str(tmp_path / "cli"), "--frames", "1", "--seed", "4", "--depth", "sgbm",
                 "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 1
    meta = json.loads((tmp_path / "cli" / "frames" / "000000.json").read_text())
    assert meta["depth"] == "sgbm"


def test_isolated_pixels_shade_without_overflow():
    """A wire thinner than a pixel against the sky leaves pixels with no neighbour on their
    surface: their normal must stay finite."""
    import warnings

    stereo = SgbmStereo(SMALL, num_disparities=16)
    pair = stereo.render((Cylinder((5.0, 0.0, 0.0), (0.0, 0.0, -1.0), 0.005, 5.0),), LEVEL)
    assert np.isfinite(pair.depth_wide_m).any()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img_l, img_r = stereo.images(pair, np.random.default_rng(10))
    assert img_l.dtype == np.uint8 and img_r.shape == img_l.shape


def test_block_matching_sees_a_textured_wall_and_not_a_plain_one():
    """BmStereo: the same pair through cv2.StereoBM, whose texture threshold empties weakly
    textured windows (a held-out matcher: no training set uses it)."""
    from sitl.stereo_sgbm import BmStereo

    bm = BmStereo(HALF, num_disparities=32, block_size=9)
    textured, left = bm.depth((_wall(4.0),), LEVEL, rng=np.random.default_rng(2))
    plain, _ = bm.depth((_wall(4.0, textured=False),), LEVEL, rng=np.random.default_rng(2))
    sigma_z = 4.0 * 4.0 * 0.5 / FB_HALF
    assert np.mean(np.abs(textured - 4.0) <= sigma_z) > 0.8
    assert np.count_nonzero(plain) < 0.2 * plain.size


def test_block_matching_settings_are_checked_and_randomised_ones_run():
    from sitl.stereo_sgbm import BmStereo

    with pytest.raises(ValueError, match="odd"):
        BmStereo(SMALL, block_size=4)
    with pytest.raises(ValueError, match="prefilter"):
        BmStereo(SMALL, prefilter="median")
    rng = np.random.default_rng(7)
    for _ in range(3):
        depth, left = BmStereo.randomised(SMALL, rng).depth((Ground(0.0), _wall(12.0)), LEVEL, rng=rng)
        assert depth.dtype == np.float32 and depth.shape == (SMALL.height, SMALL.width)
        valid = depth > 0
        assert valid.any() and np.all(depth[valid] <= np.float32(SMALL.max_depth_m))


def test_dataset_make_with_block_matching(tmp_path):
    from companion.dataset_cli import main

    assert main(["make", str(tmp_path / "bm"), "--frames", "1", "--seed", "4", "--depth", "bm",
                 "--no-progress"]) == 0
    assert json.loads((tmp_path / "bm" / "frames" / "000000.json").read_text())["depth"] == "bm"


def test_surface_normal_is_finite_and_unit_for_far_grazing_hits():
    """A ray-cast hit far past any camera's range (a grazing ray) must not overflow float32
    in the normal's squares; ordinary depths give the formula's normal unchanged."""
    import warnings

    from sitl.stereo_sgbm import _NORMAL_Z_MAX_M, _surface_normal_cam

    f32 = np.float32
    z = np.array([0.7, 12.0, 4e5, 1e15, 3e37], f32)
    gu = np.array([0.01, -3.0, 1e9, 1e17, 1e38], f32)
    gv = np.array([0.0, 2.0, -1e9, 1e17, -1e38], f32)
    x = np.array([0.1, -0.9, 0.5, 0.99, -0.99], f32)
    y = np.array([-0.2, 0.4, 0.3, 0.5, 0.5], f32)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        n = np.stack(_surface_normal_cam(z, gu, gv, x, y, 350.0, 350.0))
    assert np.all(np.isfinite(n))
    assert np.allclose(np.linalg.norm(n.astype(float), axis=0), 1.0, atol=1e-5)
    near = z < _NORMAL_Z_MAX_M  # below the clip: exactly the formula, in float32
    cap = f32(100.0) * z[near]
    fzu = f32(350.0) * np.clip(gu[near], -cap, cap)
    fzv = f32(350.0) * np.clip(gv[near], -cap, cap)
    nz = -(z[near] + x[near] * fzu + y[near] * fzv)
    inv = f32(1.0) / np.sqrt(fzu * fzu + fzv * fzv + nz * nz)
    assert np.array_equal(n[:, near], np.stack((fzu * inv, fzv * inv, nz * inv)))


def test_left_right_check_keeps_consistent_and_drops_inconsistent_pixels():
    """BmStereo's own left-right check: a left pixel with disparity d stays when the right
    view at x - d agrees within the limit, and becomes invalid (-16) when it disagrees, has no
    disparity there, or lands outside the image."""
    from sitl.stereo_sgbm import _left_right_checked

    bad = np.int16(-16)
    d_l = np.full((2, 8), 3 * 16, np.int16)  # 3 px everywhere
    d_r = np.full((2, 8), 3 * 16, np.int16)
    d_r[0, 2] = 6 * 16  # disagrees by 3 px with left x = 5
    d_r[1, 4] = bad     # no right disparity under left x = 7
    d_l[1, 1] = bad     # already invalid
    out = _left_right_checked(d_l, d_r, 1, bad)
    assert out.dtype == np.int16
    assert out[0, 5] == bad and out[1, 7] == bad and out[1, 1] == bad
    assert np.all(out[:, :3] == bad)  # x - 3 < 0: lands outside the image
    keep = np.ones((2, 8), bool)
    keep[:, :3] = False
    keep[0, 5] = keep[1, 7] = keep[1, 1] = False
    assert np.array_equal(out[keep], d_l[keep])
    assert _left_right_checked(d_l, d_r, 3, bad)[0, 5] == d_l[0, 5]  # within a 3 px limit
