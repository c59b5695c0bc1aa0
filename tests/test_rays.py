import numpy as np
import torch

from pipeline.cameras import (
    c2w_opencv_to_opengl,
    c2w_opengl_to_opencv,
    focal_from_fov,
    intrinsics_matrix,
    look_at,
    project,
    w2c_opencv_to_c2w_opengl,
)
from pipeline.rays import get_rays, rays_from_pixels


def test_identity_camera_looks_down_minus_z_with_y_up():
    K = torch.tensor(intrinsics_matrix(10.0, 10.0, 2.0, 2.0), dtype=torch.float32)
    origins, dirs = get_rays(4, 4, K, torch.eye(4))
    assert origins.shape == dirs.shape == (4, 4, 3)
    assert torch.all(origins == 0)
    # pixel (row 0, col 0) has centre (0.5, 0.5): left of and above the principal point (2, 2)
    assert torch.allclose(dirs[0, 0], torch.tensor([-0.15, 0.15, -1.0]))
    assert torch.allclose(dirs[3, 3], torch.tensor([0.15, -0.15, -1.0]))
    assert torch.all(dirs[..., 2] == -1.0)  # unit depth: t is depth along the optical axis


def test_rays_follow_the_camera_pose():
    c2w = look_at([0.0, -4.0, 1.0], [0.0, 0.0, 0.0])
    K = intrinsics_matrix(50.0, 50.0, 16.0, 16.0)
    origins, dirs = get_rays(32, 32, torch.tensor(K), torch.tensor(c2w))
    assert torch.allclose(origins, torch.tensor(c2w[:3, 3], dtype=torch.float32).expand(32, 32, 3))
    # Points along every ray project back onto that ray's pixel centre (OpenGL c2w + K).
    pts = (origins + 2.5 * dirs).reshape(-1, 3).numpy()
    uv = project(pts, c2w, K)
    v, u = np.meshgrid(np.arange(32) + 0.5, np.arange(32) + 0.5, indexing="ij")
    assert np.allclose(uv, np.stack([u.ravel(), v.ravel()], -1), atol=1e-3)


def test_lego_cameras_look_at_the_object(lego_dir):
    import json

    meta = json.loads((lego_dir / "transforms_train.json").read_text())
    K = torch.tensor(
        intrinsics_matrix(*(2 * [focal_from_fov(400, meta["camera_angle_x"])]), 200, 200), dtype=torch.float32
    )
    for frame in meta["frames"][:10]:
        c2w = torch.tensor(frame["transform_matrix"])
        o, d = get_rays(400, 400, K, c2w)
        centre_o, centre_d = o[200, 200], d[200, 200]
        # the optical axis passes close to the origin, where the Lego model stands
        t = -(centre_o @ centre_d) / (centre_d @ centre_d)
        assert torch.linalg.norm(centre_o + t * centre_d) < 0.5


def test_a_known_colmap_pose_gives_its_known_opengl_camera():
    # Worked by hand: a COLMAP camera at (0, −4, 0) looking along world +y (at the origin), its
    # image "down" (OpenCV +y) along world −z. World-to-camera rows are the camera's axes in the
    # world: x (right) = +x, y (down) = −z, z (forward) = +y; t = −R·C.
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    w2c = np.hstack([R, (-R @ [0.0, -4.0, 0.0])[:, None]])
    assert np.allclose(w2c[:, 3], [0, 0, 4])  # the origin lies 4 units in front of the camera
    # OpenGL camera-to-world columns: right = +x, up = +z, back = −y, centre (0, −4, 0).
    expected = np.array([[1.0, 0, 0, 0], [0, 0, -1, -4], [0, 1, 0, 0], [0, 0, 0, 1]])
    assert np.allclose(w2c_opencv_to_c2w_opengl(w2c), expected)
    assert np.allclose(look_at([0.0, -4.0, 0.0], [0.0, 0.0, 0.0]), expected)
    # ... and back: the OpenCV camera-to-world has columns right, down, forward.
    cv = np.array([[1.0, 0, 0, 0], [0, 0, 1, -4], [0, -1, 0, 0], [0, 0, 0, 1]])
    assert np.allclose(c2w_opencv_to_opengl(cv), expected) and np.allclose(c2w_opengl_to_opencv(expected), cv)
    # Its rays: the centre pixel looks at the origin, the top row looks up (+z), the left column left (−x).
    K = torch.tensor(intrinsics_matrix(10.0, 10.0, 5.0, 5.0), dtype=torch.float32)
    c2w = torch.tensor(expected, dtype=torch.float32)
    o, d = get_rays(10, 10, K, c2w)
    o_c, d_c = rays_from_pixels(torch.tensor([5.0]), torch.tensor([5.0]), K, c2w)  # the principal point
    assert torch.allclose(o_c + 4.0 * d_c, torch.zeros(1, 3), atol=1e-6)
    assert torch.all(d[0, :, 2] > 0) and torch.all(d[-1, :, 2] < 0)
    assert torch.all(d[:, 0, 0] < 0) and torch.all(d[:, -1, 0] > 0)
    assert torch.allclose(d[..., 1], torch.ones(10, 10))  # unit depth along the forward axis +y


def test_focal_from_fov_matches_lego():
    assert abs(focal_from_fov(800, 0.6911112070083618) - 1111.1) < 0.1
    assert abs(focal_from_fov(400, 0.6911112070083618) - 555.6) < 0.1
