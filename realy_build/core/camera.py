"""Pinhole cameras in the OpenCV convention, their Blender equivalent, and the REALY view sampler.

Conventions (written into every camera JSON the renderer saves, see :meth:`Camera.to_json`):

* world-to-camera ``x_cam = R @ x_world + t``; camera x right, y down, z forward (OpenCV);
* pixel ``(u, v) = (fx x/z + cx, fy y/z + cy)`` with pixel centres on integers: the centre of the
  top-left pixel is (0, 0), its outer corner (-0.5, -0.5);
* depth is planar: the camera-space z of the surface point seen through a pixel centre, in the
  units of the input mesh.

The Blender side (``../shared/NOTES.md``, "Camera from OpenCV intrinsics", verified against the
analytic depth of a sphere): horizontal sensor fit, ``lens = fx * sensor_width / W``, shifts
``((W/2 - (cx + 0.5)) / max(W, H), ((cy + 0.5) - H/2) / max(W, H))``, and the camera object's
``matrix_world = [R^T | C] @ diag(1, -1, -1, 1)`` with ``C = -R^T t`` (Blender cameras look down
their -z axis with y up), set as a location and a quaternion so that the float32 values Blender
stores can be read back exactly. Only numpy: this module is imported inside Blender's Python.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SENSOR_WIDTH_MM = 36.0
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes <-> Blender camera axes

CONVENTIONS = {
    "extrinsics": "OpenCV world-to-camera: x_cam = R @ x_world + t; camera x right, y down, z forward",
    "pixel_centres": "integer pixel coordinates are pixel centres; the top-left pixel's centre is (0, 0)",
    "depth": "planar depth: camera-space z of the surface seen through each pixel centre, in the mesh's units;"
             " 0 where no surface is seen",
    "image_rows": "row 0 is the top of the image",
}


@dataclass
class Camera:
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) world-to-camera rotation
    t: np.ndarray  # (3,)
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (n, 2) and planar depths (n,) of world points."""
        cam = np.asarray(points, dtype=np.float64) @ self.R.T + self.t
        uv = cam @ self.K.T
        return uv[:, :2] / uv[:, 2:3], cam[:, 2]

    def backproject(self, depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """World points (n, 3) of the pixels with depth > 0 (and ``mask``), row-major order."""
        keep = depth > 0 if mask is None else (mask & (depth > 0))
        v, u = np.nonzero(keep)
        z = depth[v, u].astype(np.float64)
        rays = np.linalg.solve(self.K, np.vstack([u, v, np.ones_like(u)]).astype(np.float64))
        cam = (rays * z).T
        return (cam - self.t) @ self.R

    def cropped(self, x0: float, y0: float, side: float, size: int) -> Camera:
        """The camera of the square window [x0, x0 + side) x [y0, y0 + side) (pixel-edge units,
        i.e. x0 = -0.5 is the image's left edge) resampled to ``size`` x ``size`` pixels."""
        s = size / side
        K = self.K.copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 1] *= s
        K[0, 2] = (self.K[0, 2] - x0) * s - 0.5
        K[1, 2] = (self.K[1, 2] - y0) * s - 0.5
        return Camera(K, self.R.copy(), self.t.copy(), size, size)

    # -------------------------------------------------------------------------------- Blender
    def blender_intrinsics(self) -> dict:
        """Lens, sensor and shift of an equivalent Blender camera (square pixels, no skew)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        if abs(fx - fy) > 1e-9 * fx or abs(self.K[0, 1]) > 1e-12:
            raise ValueError("only square pixels without skew map onto a Blender camera (fx == fy, K[0,1] == 0)")
        W, H = self.width, self.height
        return {"lens": fx * SENSOR_WIDTH_MM / W, "sensor_width": SENSOR_WIDTH_MM, "sensor_fit": "HORIZONTAL",
                "shift_x": (W / 2 - (cx + 0.5)) / max(W, H), "shift_y": ((cy + 0.5) - H / 2) / max(W, H),
                "resolution_x": W, "resolution_y": H}

    def blender_matrix_world(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.R.T
        M[:3, 3] = self.centre
        return M @ _FLIP

    def blender_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Location and unit quaternion (w, x, y, z) of the Blender camera object."""
        return self.centre, quaternion_from_matrix(self.blender_matrix_world()[:3, :3])

    @classmethod
    def from_blender(cls, lens: float, sensor_width: float, shift_x: float, shift_y: float, width: int,
                     height: int, location, quaternion) -> Camera:
        """Inverse of :meth:`blender_intrinsics` and :meth:`blender_pose`, in float64.

        Fed with the float32 values a Blender camera holds, this gives exactly the camera Blender
        renders with (up to Blender's own float32 arithmetic, ~1e-7 relative), and feeding the
        result back through :meth:`blender_pose` reproduces the same float32 values: the round
        trip K, R, t -> Blender -> K, R, t is exact.
        """
        fx = lens * width / sensor_width
        m = max(width, height)
        cx = width / 2 - shift_x * m - 0.5
        cy = shift_y * m + height / 2 - 0.5
        K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
        Rb = matrix_from_quaternion(np.asarray(quaternion, dtype=np.float64))
        R = (Rb @ _FLIP[:3, :3]).T
        return cls(K, R, -R @ np.asarray(location, dtype=np.float64), int(width), int(height))

    # ----------------------------------------------------------------------------------- JSON
    def to_json(self, **extra) -> dict:
        return {"K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(), "width": self.width,
                "height": self.height, "conventions": CONVENTIONS, **extra}

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        return cls(np.array(d["K"], dtype=np.float64), np.array(d["R"], dtype=np.float64),
                   np.array(d["t"], dtype=np.float64), int(d["width"]), int(d["height"]))


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        w = np.sqrt(1 + tr) / 2
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    else:
        a, b, c = (i - 1), i % 3, (i + 1) % 3
        v = np.sqrt(1 + R[a, a] - R[b, b] - R[c, c]) / 2
        q = np.zeros(4)
        q[0] = (R[c, b] - R[b, c]) / (4 * v)
        q[1 + a] = v
        q[1 + b] = (R[b, a] + R[a, b]) / (4 * v)
        q[1 + c] = (R[c, a] + R[a, c]) / (4 * v)
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first (as Blender does)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(K: np.ndarray, width: int, height: int, eye: np.ndarray, target: np.ndarray,
            up: np.ndarray) -> Camera:
    """The camera at ``eye`` looking at ``target`` with image-up along ``up``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))  # right-handed x = y * z with the camera's y = -up (image down)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return Camera(np.asarray(K, float), R, -R @ np.asarray(eye, float), int(width), int(height))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def orbit(frontal: Camera, target: np.ndarray, rotation: np.ndarray) -> Camera:
    """The frontal camera moved rigidly by ``rotation`` (world frame) about ``target``."""
    target = np.asarray(target, float)
    eye = target + rotation @ (frontal.centre - target)
    R = frontal.R @ rotation.T
    return Camera(frontal.K.copy(), R, -R @ eye, frontal.width, frontal.height)


def sample_view_rotations(seed: int, n: int, min_angle_deg: float, max_angle_deg: float,
                          max_roll_deg: float, frontal_R: np.ndarray) -> list[np.ndarray]:
    """``n`` seeded rotations about axes through the target, of total angle in [min, max) degrees.

    The angle is uniform in [min, max). The axis has a component f along the viewing direction
    (the roll part: roll ~ f x angle) drawn uniformly with |f| x angle <= ``max_roll_deg``, and a
    uniformly oriented component in the image plane (yaw and pitch). The total angle is the
    angle of the relative rotation between the view and the frontal camera.
    """
    rng = np.random.default_rng(seed)
    x, y, view = frontal_R
    out = []
    for _ in range(n):
        angle = rng.uniform(min_angle_deg, max_angle_deg)
        fmax = min(1.0, max_roll_deg / angle) if angle > 0 else 0.0
        f = rng.uniform(-fmax, fmax)
        phi = rng.uniform(0.0, 2 * np.pi)
        axis = np.sqrt(1 - f * f) * (np.cos(phi) * x + np.sin(phi) * y) + f * view
        out.append(rotation_about(axis, np.radians(angle)))
    return out


# ------------------------------------------------------------------------------------ framing


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def centred_intrinsics(focal_px: float, size: int) -> np.ndarray:
    """K of a square ``size`` x ``size`` image with the optical axis through its centre (OpenCV
    pixel-centre convention: the centre is at ``(size - 1) / 2``)."""
    c = (size - 1) / 2.0
    return intrinsics(focal_px, focal_px, c, c)


def distance_to_fit(extent: float, K: np.ndarray, size: int, fill: float, depth: float = 0.0) -> float:
    """Camera distance at which an object of ``extent`` (across the image) spans ``fill`` of a
    ``size``-pixel image under the focal length of ``K``, plus ``depth`` (the object's own depth in
    front of the point looked at)."""
    return extent * K[0, 0] / (fill * size) + depth


def fit_camera(vertices: np.ndarray, K: np.ndarray, width: int, height: int, forward: np.ndarray, up: np.ndarray,
               fill: float) -> tuple[Camera, np.ndarray]:
    """The camera looking along ``forward`` at the bounding-box centre of ``vertices`` from the
    distance at which their projection spans ``fill`` of the image (bisection on the projected
    span); returns the camera and the point it looks at."""
    fwd, up = _unit(forward), _unit(up)
    v = vertices if len(vertices) <= 20000 else vertices[np.linspace(0, len(vertices) - 1, 20000).astype(int)]
    target = (v.min(axis=0) + v.max(axis=0)) / 2
    depth_extent = np.abs((v - target) @ fwd).max()

    def span(d):
        cam = look_at(K, width, height, target - fwd * d, target, up)
        uv, z = cam.project(v)
        return max((uv[:, 0].max() - uv[:, 0].min()) / width, (uv[:, 1].max() - uv[:, 1].min()) / height)

    lo, hi = depth_extent * 1.05 + 1e-9, depth_extent * 2 + 1.0
    while span(hi) > fill:
        hi *= 2
    for _ in range(60):  # bisection: the span shrinks as the camera backs away
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if span(mid) > fill else (lo, mid)
    return look_at(K, width, height, target - fwd * hi, target, up), target


def pixel_rays(cam: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions (world frame) of the rays through pixels ``uv`` (n, 2)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    d_cam = np.linalg.solve(cam.K, np.vstack([uv.T, np.ones(len(uv))])).T
    d = d_cam @ cam.R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.repeat(cam.centre[None], len(uv), axis=0), d
