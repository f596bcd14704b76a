import numpy as np
from bench_scripts import load_bench
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.box_refine import refine_box, refined_box_bound
from companion.types import camera_preset

CAM = camera_preset("zed-vga")


def _scene():
    depth = np.full((CAM.height, CAM.width), 30.0, np.float32)
    depth[150:190, 300:400] = 5.0  # a wide airframe at 5 m
    depth[190:200, 310:320] = 5.3  # a leg
    return depth


def test_a_too_small_box_grows_to_the_depth_silhouette():
    assert refine_box(_scene(), (330, 160, 370, 180), CAM) == (300, 150, 400, 200)


def test_a_box_on_something_larger_than_the_window_is_kept():
    depth = np.full((CAM.height, CAM.width), 5.0, np.float32)  # a wall at the drone's depth
    assert refine_box(depth, (330, 160, 370, 180), CAM) == (330, 160, 370, 180)


def test_a_box_without_valid_depth_is_kept():
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    assert refine_box(depth, (10, 10, 20, 20), CAM) == (10, 10, 20, 20)


def test_a_right_box_stays_put_and_touching_the_image_edge_is_fine():
    depth = np.full((CAM.height, CAM.width), 30.0, np.float32)
    depth[0:20, 0:30] = 4.0
    assert refine_box(depth, (0, 0, 30, 20), CAM) == (0, 0, 30, 20)


@settings(max_examples=60, deadline=None)
@given(st.integers(-20, 660), st.integers(-20, 360), st.integers(1, 120), st.integers(1, 90),
       st.integers(0, 2**31 - 1))
def test_the_refined_box_never_leaves_its_bound(x0, y0, w, h, seed):
    rng = np.random.default_rng(seed)
    depth = np.full((CAM.height, CAM.width), 30.0, np.float32)
    for _ in range(4):  # blobs of any size at drone depths, some merging with the box
        cx, cy = int(rng.integers(CAM.width)), int(rng.integers(CAM.height))
        depth[max(0, cy - int(rng.integers(1, 80))):cy + int(rng.integers(1, 80)),
              max(0, cx - int(rng.integers(1, 120))):cx + int(rng.integers(1, 120))] = rng.uniform(2, 12)
    box = (x0, y0, x0 + w, y0 + h)
    got = refine_box(depth, box, CAM)
    bx0, by0, bx1, by1 = refined_box_bound(box, CAM.width, CAM.height)
    assert bx0 <= got[0] and by0 <= got[1] and got[2] <= bx1 and got[3] <= by1
    assert got[0] <= box[0] and got[1] <= box[1] and got[2] >= box[2] and got[3] >= box[3]


def test_sixteen_bit_labels_only_where_every_labelling_fits():
    import cv2

    from companion.box_refine import _label_type

    assert _label_type((376, 672)) == cv2.CV_16U
    assert _label_type((720, 1280)) == cv2.CV_32S
    worst = np.zeros((376, 672), np.uint8)
    worst[::2, ::2] = 1  # one component per 2 x 2 block: the most 8-connectivity allows
    n, labels, _, _ = cv2.connectedComponentsWithStats(worst, connectivity=8, ltype=_label_type(worst.shape))
    assert n - 1 == 188 * 336 and labels.max() == n - 1


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([1, 40, 2047, 2048, 5000, 60000]),
       st.sampled_from(["spread", "cluster", "quantised", "few_equal", "narrow"]),
       st.sampled_from([np.float32, np.float64]), st.sampled_from([1, 3, 20, 5, 50]))
def test_nearest_dense_depth_is_the_full_sorts_answer(seed, n, kind, dtype, share):
    """The histogram search finds the very run one full sort finds, on spread depths (the
    ground), a drone in front of them, stereo-quantised depths (ties), a few equal depths and
    a narrow band; min_count from 1 to half of the depths."""
    from companion.box_refine import nearest_dense_depth

    rng = np.random.default_rng(seed)
    if kind == "spread":
        z = rng.uniform(0.3, 20, n)
    elif kind == "cluster":
        z = np.concatenate([rng.uniform(0.3, 20, n - n // 3),
                            rng.normal(rng.uniform(1, 15), rng.uniform(0.01, 0.3), n // 3)])
    elif kind == "quantised":
        z = np.round(rng.uniform(0.3, 20, n) * 8) / 8
    elif kind == "few_equal":
        k = min(n, 40)
        z = np.concatenate([rng.uniform(0.3, 20, n - k), np.full(k, rng.uniform(1, 10))])
    else:
        z = rng.uniform(5, 5.3 + rng.uniform(0, 2), n)
    z = rng.permutation(z).astype(dtype)
    min_count = max(1, n // share) if share > 1 else 3
    plain = load_bench("box_stages").nearest_dense_depth_plain
    assert nearest_dense_depth(z, min_count) == plain(z, min_count)


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(-20, 660), st.integers(-20, 360), st.integers(1, 400),
       st.integers(1, 300))
def test_the_refined_box_is_the_plain_forms(seed, x0, y0, w, h):
    """Label counts by np.bincount and the histogram's nearest dense depth: the boxes of
    np.unique and one full sort (bench/box_stages.py holds those plain forms)."""
    rng = np.random.default_rng(seed)
    yy = np.arange(CAM.height, dtype=np.float32)[:, None]
    depth = np.broadcast_to(30.0 - 25.0 * yy / CAM.height, (CAM.height, CAM.width)).copy()  # ground
    for _ in range(5):
        cx, cy = int(rng.integers(CAM.width)), int(rng.integers(CAM.height))
        depth[max(0, cy - int(rng.integers(1, 90))):cy + int(rng.integers(1, 90)),
              max(0, cx - int(rng.integers(1, 140))):cx + int(rng.integers(1, 140))] = rng.uniform(1, 15)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    box = (x0, y0, x0 + w, y0 + h)
    got = refine_box(depth, box, CAM)
    with load_bench("box_stages").plain_stages():
        assert got == refine_box(depth, box, CAM)
