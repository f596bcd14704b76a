import numpy as np

from companion.box_refine import refine_box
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
