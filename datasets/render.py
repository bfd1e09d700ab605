"""Open3D ray-casting renderer: z-depth, RGB and semantic mask of a world seen by the drone.

The static scene (terrain, road, objects) is merged into ONE triangle mesh and put in a
``RaycastingScene`` once per world, so a hit's ``primitive_id`` is directly its row in
flat per-triangle tables (Lambert-shaded colour, texture gain, semantic id); only
``t_hit`` and ``primitive_ids`` are read from Open3D. The car lives in its own small
scene, built once in its body frame; its rows follow the static ones, and its rays are
cast only inside the car's projected bounding box, keeping the nearer hit. Depth is
always returned; ``outputs`` selects RGB and mask. Config and output names:
``datasets/render_config.py``; sensor noise: ``datasets/noise.py``; labels:
``datasets/labels.py``; in a child process: ``datasets/render_process.py``.

Conventions (docs/ARCHITECTURE.md): depth is z-depth [m], float32, 0 = no return;
``create_rays_pinhole`` casts pixel (u, v) through K^-1 [u + 0.5, v + 0.5, 1] with a
camera-frame z of 1, so ``t_hit`` is already the z-depth. All camera maths comes from
``perception/camera.py``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from uavguide.angles import wrap_angle
from uavguide.car import PRIUS, Car
from uavguide.datasets.meshes import car_body_rows, car_mesh
from uavguide.datasets.noise import (
    depth_noise,
    gauss_table,
    stereo_k,
    uniform_u8,
)
from uavguide.datasets.render_config import (  # noqa: F401 (re-exported)
    IMAGES,
    LOOKS,
    OUTPUTS,
    RenderConfig,
    check_outputs,
)
from uavguide.datasets.texture import world_texture
from uavguide.perception import camera
from uavguide.rules import SEM_GROUND, SEM_ROAD

_SKY_RGB = (0.62, 0.72, 0.86)  # colour of rays that hit nothing (rare looking down)
_NEAR_M = 0.05  # [m] corners closer than this to the camera plane disable the car ray window


@dataclass(frozen=True)
class CarState:
    """Car chassis-centre pose (truth): on the ground, [m] and [rad] (ZYX like camera.Pose)."""

    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float

    def world_from_body(self) -> np.ndarray:
        """4x4 transform taking car body-frame points to the world."""
        T = np.eye(4)
        T[:3, :3] = camera.rotation_rpy(self.roll, self.pitch, self.yaw)
        T[:3, 3] = (self.x, self.y, self.z)
        return T


@dataclass
class SceneCast:
    """The world's part of a frame before the car and the noise (``Renderer.cast_scene``)."""

    t: np.ndarray  # (H, W) float32 ray distance (z-depth) [m], inf = miss
    tri: np.ndarray  # (H, W) hit triangle's row in the renderer's tables
    pose: camera.Pose
    window: tuple[int, int, int, int] | None = None  # (u0, v0, w, h) [px], None = full frame
    rays: object = None  # the Open3D rays when cast in this process (else recomputed)


@dataclass
class Frame:
    """One rendered frame; see docs/ARCHITECTURE.md."""

    depth: np.ndarray  # (H, W) float32 [m], 0 = no return
    rgb: np.ndarray | None  # (H, W, 3) uint8, RGB order
    mask: np.ndarray | None  # (H, W) uint8 semantic ids
    K: np.ndarray  # (3, 3)
    pose: camera.Pose  # drone body pose
    T_world_cam: np.ndarray  # (4, 4)
    car: CarState | None  # truth, None when no car in the world
    look: str
    car_pixels_unoccluded: int = 0  # car pixels in the image were nothing in front of it
    # (u0, v0, w, h) [px] of the full image when only that window was rendered (K is then
    # the window's: principal point shifted by (u0, v0)); None for a full frame
    window: tuple[int, int, int, int] | None = None


def crop_frame(frame: Frame, window) -> Frame:
    """The (u0, v0, w, h) [px] window of a full frame, as ``render(..., window=)`` gives it
    (same pixels, K of the window; noise as drawn for the full frame)."""
    if frame.window is not None:
        raise ValueError(f"crop_frame needs a full frame, got a window {frame.window}")
    H, W = frame.depth.shape
    (u0, v0, w, h), K = camera.window_intrinsics(window, frame.K, W, H)
    rows, cols = slice(v0, v0 + h), slice(u0, u0 + w)
    return dataclasses.replace(
        frame,
        depth=frame.depth[rows, cols],
        rgb=None if frame.rgb is None else frame.rgb[rows, cols],
        mask=None if frame.mask is None else frame.mask[rows, cols],
        K=K,
        window=(u0, v0, w, h),
    )


def _triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) float32 unit normals (right-handed winding); degenerate ones point up."""
    v = vertices.astype(np.float32, copy=False)
    n = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    bad = norm[:, 0] < 1e-12
    n = n / np.where(bad[:, None], 1.0, norm)
    n[bad] = (0.0, 0.0, 1.0)
    return n.astype(np.float32)


def _as_rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


class Renderer:
    """Ray-cast depth, RGB and semantic mask of ``world`` (anything with ``meshes()`` and
    ``ground_height(x, y)``) from drone poses.

    ``car`` (a MeshPart in the body frame) defaults to ``meshes.car_mesh()``, the mesh of
    ``car_geometry`` (a ``uavguide.car.Car``: axles and track pose it on the ground),
    which defaults to ``PRIUS``. ``scene_of``: a renderer of the same world whose static
    scene and triangle normals this one uses (``sharing_scene``).
    """

    def __init__(self, world, config: RenderConfig | None = None, car=None,
                 car_geometry: Car = PRIUS, scene_of: Renderer | None = None):  # fmt: skip
        self.world = world
        self.config = config = config if config is not None else RenderConfig()
        # Open3D threads per ray cast; 0 = all cores. Any value gives the same image.
        self.cast_threads = 0
        self.intrinsics = config.intrinsics
        self.K = self.intrinsics.K
        self._K_o3d = o3d.core.Tensor(self.K)
        self._rng = np.random.default_rng(config.seed)
        sun = np.asarray(config.sun_direction, dtype=np.float32)
        self._sun = sun / np.linalg.norm(sun)
        # RGB sensor noise: a 256-level normal table (tails cut at 2.9 sigma) [8-bit levels]
        self._rgb_noise_table = np.float32(config.rgb_noise_sigma) * gauss_table(256)
        self._stereo_k = stereo_k(config.noise, config.hfov_deg)  # [1/m]

        parts = list(world.meshes())
        if not parts:
            raise ValueError("world.meshes() returned no mesh parts")
        car = car if car is not None else car_mesh(car_geometry)
        self._car_part = car
        self.car_geometry = car_geometry
        # (T_car,) bool: the painted body rows of the car's tables (set_car_paint)
        self._car_body = car_body_rows(car, car_geometry.paint)
        self.car_paint = tuple(float(v) for v in car_geometry.paint)
        self._car_vertices = np.asarray(car.vertices, dtype=np.float32)
        self._car_triangles = np.asarray(car.triangles, dtype=np.uint32)
        self._car_normals_body = _triangle_normals(self._car_vertices, self._car_triangles)
        self._car_corners = self._bbox_corners(self._car_vertices)  # (8, 3) body frame

        if scene_of is None:
            vertices, triangles = self._build_static(parts)
            self._static_normals = _triangle_normals(vertices, triangles)  # (T, 3) float32
        else:  # the scene is the costly part; the look only colours its hits
            self.n_static, self._static_mesh = scene_of.n_static, None
            self._scene_built, self._static_normals = scene_of._scene, scene_of._static_normals
        self._build_tables(parts, car, self._static_normals)
        # The car's scene is built once, in its body frame; its rays are moved into that
        # frame per frame (a rigid move keeps t_hit), so set_car rebuilds nothing.
        self._car_scene = o3d.t.geometry.RaycastingScene()
        self._car_scene.add_triangles(
            o3d.core.Tensor(self._car_vertices), o3d.core.Tensor(self._car_triangles)
        )
        self.car: CarState | None = None
        if config.car_paint is not None:
            self.set_car_paint(config.car_paint)

    # -- scene and per-triangle tables ---------------------------------------------------
    def _build_static(self, parts) -> tuple[np.ndarray, np.ndarray]:
        """One merged mesh of all static parts in one scene: a hit's primitive id is then
        its row in the per-triangle tables. Returns the merged (V, 3) and (T, 3) arrays."""
        verts, tris, base = [], [], 0
        for p in parts:
            v = np.asarray(p.vertices, dtype=np.float32)
            t = np.asarray(p.triangles, dtype=np.int64)
            if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
                raise ValueError(f"mesh part {p.name!r}: vertices must be (V, 3), triangles (T, 3)")
            verts.append(v)
            tris.append(t + base)
            base += len(v)
        vertices = np.concatenate(verts)
        triangles = np.concatenate(tris).astype(np.uint32)
        self.n_static = len(triangles)
        self._static_mesh = (vertices, triangles)  # the scene is built at the first cast
        self._scene_built: o3d.t.geometry.RaycastingScene | None = None
        return vertices, triangles

    @property
    def _scene(self) -> o3d.t.geometry.RaycastingScene:
        """The static scene, built at the first cast: a renderer whose casts run in a
        render process (``finish`` only) never builds it. Embree's parallel build also
        slows down several-fold while another process loads the cores."""
        if self._scene_built is None:
            vertices, triangles = self._static_mesh
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
            # Embree builds its BVH at the first query (~0.4 s for a world): one ray
            # here, so that a render process is ready when it says so, not a frame later.
            scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, -1]], np.float32)))
            self._scene_built, self._static_mesh = scene, None
        return self._scene_built

    def build_scene(self) -> None:
        """Build the static scene (and its BVH) now rather than at the first cast."""
        _ = self._scene

    def sharing_scene(self, config: RenderConfig) -> Renderer:
        """A ``Renderer`` of this world with ``config`` that casts in this renderer's scene
        (the camera must be the same; the scene is the costly part, and the look only
        colours its hits)."""
        new = Renderer(self.world, config, self._car_part, self.car_geometry, scene_of=self)
        new.cast_threads = self.cast_threads
        return new

    def _build_tables(self, parts, car, normals: np.ndarray) -> None:
        """Per-triangle tables, static triangles first, then the car's, then one 'sky' row
        for misses: ``_colour`` (N, 3) float32, the shaded colour in 8-bit units plus 0.5
        (so truncation rounds); ``_gain`` (N,) float32 texture gain; ``_sem`` (N,) uint8
        semantic ids. Frames gather them with ``np.take`` (~5x faster than fancy indexing).

        Lambert shading is flat per triangle and the sun is fixed, so it is computed here
        once and a frame only gathers it. The lit side is known: terrain and road are
        height fields seen from above (their normals are turned up), objects and the car
        are closed meshes wound CCW from outside (datasets/meshes.py), so the side the
        camera sees is the outward one."""
        cfg = self.config
        n = self.n_static + len(self._car_triangles) + 1
        self._miss = n - 1
        self._car_offset = self.n_static
        colour = np.zeros((n, 3), dtype=np.float32)
        gain = np.zeros(n, dtype=np.float32)
        sem = np.empty(n, dtype=np.uint8)
        textured = cfg.look == "summer" and cfg.texture_amplitude > 0
        start = 0
        for p in [*parts, car]:
            k = len(p.triangles)
            rows = slice(start, start + k)
            sem[rows] = p.semantic
            albedo = np.asarray(p.albedo, dtype=np.float32).reshape(-1, 3)
            if len(albedo) == 1:
                albedo = np.repeat(albedo, k, axis=0)
            if len(albedo) != k:
                raise ValueError(f"mesh part {p.name!r}: albedo must be (T, 3), got {albedo.shape}")
            albedo = np.clip(albedo, 0.0, 1.0)
            if p is car:
                self._car_albedo = albedo
                colour[rows, :3] = self._shaded(albedo, self._car_normals_body, snow=False)
            else:
                nrm = normals[rows]
                if p.semantic in (SEM_GROUND, SEM_ROAD):
                    nrm = np.where(nrm[:, 2:3] < 0, -nrm, nrm)
                colour[rows, :3] = self._shaded(albedo, nrm, snow=cfg.look == "winter")
                gain[rows] = cfg.texture_amplitude if textured else 0.0
            start += k
        colour[self._miss] = 255.0 * np.array(_SKY_RGB) + 0.5
        sem[self._miss] = SEM_GROUND
        self._colour, self._gain, self._sem = colour, gain, sem
        self._textured = textured

    def _shaded(self, albedo: np.ndarray, normals: np.ndarray, snow: bool) -> np.ndarray:
        """(k, 3) float32 colour [8-bit units] of triangles with albedo and unit normals (k, 3)."""
        cfg = self.config
        lam = np.maximum(normals @ self._sun, 0.0)[:, None]  # (k, 1) Lambert term
        if snow:  # plain white between snow_range's ends, whatever the summer albedo
            lo, hi = cfg.snow_range
            c = np.broadcast_to(lo + (hi - lo) * lam, albedo.shape)
        else:
            c = albedo * (cfg.ambient + (1.0 - cfg.ambient) * lam)
        return (255.0 * c + 0.5).astype(np.float32)  # + 0.5: uint8 truncation then rounds

    @staticmethod
    def _bbox_corners(v: np.ndarray) -> np.ndarray:
        lo, hi = v.min(axis=0), v.max(axis=0)
        return np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )

    # -- car -----------------------------------------------------------------------------
    def car_pose_on_ground(self, x: float, y: float, yaw: float) -> CarState:
        """Chassis pose resting on the terrain: the plane through the four wheel contacts."""
        g = self.car_geometry
        c, s = math.cos(yaw), math.sin(yaw)
        fwd = np.array([g.front_axle_m, g.front_axle_m, -g.rear_axle_m, -g.rear_axle_m])
        left = np.array([1.0, -1.0, 1.0, -1.0]) * g.track_m / 2.0
        wx = x + c * fwd - s * left
        wy = y + s * fwd + c * left
        h = np.asarray(self.world.ground_height(wx, wy), dtype=float).reshape(4)
        if not np.all(np.isfinite(h)):
            raise ValueError(f"ground height under the car at ({x:.2f}, {y:.2f}) is not finite")
        h_front, h_rear = h[:2].mean(), h[2:].mean()
        h_left, h_right = h[0::2].mean(), h[1::2].mean()
        wheelbase = g.front_axle_m + g.rear_axle_m
        pitch = math.atan2(h_rear - h_front, wheelbase)  # nose up is negative pitch (ZYX)
        roll = math.atan2(h_left - h_right, g.track_m)  # left side up is positive roll
        z = h_rear + (h_front - h_rear) * g.rear_axle_m / wheelbase
        return CarState(float(x), float(y), float(z), roll, pitch, float(wrap_angle(yaw)))

    def set_car(self, x, y=None, yaw=None) -> CarState | None:
        """Put the car at (x, y) [m], yaw [rad] on the terrain; ``set_car(None)`` removes it."""
        if x is None:
            self.car = None
            return None
        if y is None or yaw is None:
            raise ValueError("set_car needs x, y and yaw (or None to remove the car)")
        state = self.car_pose_on_ground(float(x), float(y), float(yaw))
        T = state.world_from_body()
        normals = self._car_normals_body @ T[:3, :3].T.astype(np.float32)
        self._colour[self._car_offset : self._miss] = self._shaded(
            self._car_albedo, normals, snow=False
        )
        self.car = state
        return state

    def set_car_paint(self, paint) -> None:
        """Paint the car's body (r, g, b) in [0, 1], in every look (snow covers the world,
        not the car); the glass and tyres keep theirs. The car's colour table is reshaded
        at once, so a placed car shows the new paint in the next frame."""
        rgb = np.clip(np.asarray(paint, dtype=np.float32).reshape(3), 0.0, 1.0)
        self.car_paint = tuple(float(v) for v in rgb)
        self._car_albedo = self._car_albedo.copy()
        self._car_albedo[self._car_body] = rgb
        if self.car is not None:
            self.set_car(self.car.x, self.car.y, self.car.yaw)
        else:
            self._colour[self._car_offset : self._miss] = self._shaded(
                self._car_albedo, self._car_normals_body, snow=False
            )

    def _car_window(self, T_cam_world, K, W: int, H: int) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (u0, u1, v0, v1) of a W x H image with intrinsics K holding the
        car's projection, or None if off-image."""
        corners = camera.transform_points(self.car.world_from_body(), self._car_corners)
        uv, z = camera.project(corners, K, T_cam_world)
        if np.any(z < _NEAR_M):
            return (0, W, 0, H)  # the box straddles the camera plane: cast everything
        u0 = max(int(math.floor(uv[:, 0].min())) - 1, 0)
        u1 = min(int(math.ceil(uv[:, 0].max())) + 1, W)
        v0 = max(int(math.floor(uv[:, 1].min())) - 1, 0)
        v1 = min(int(math.ceil(uv[:, 1].max())) + 1, H)
        if u0 >= u1 or v0 >= v1:
            return None
        return (u0, u1, v0, v1)

    # -- rendering -----------------------------------------------------------------------
    def render(self, pose: camera.Pose, rng=None, outputs=IMAGES, window=None,
               binning: int = 1) -> Frame:  # fmt: skip
        """Render a frame from drone ``pose``. ``rng`` (Generator or seed; None: the
        renderer's own, seeded by ``config.seed``) draws the depth and sensor noise.
        ``outputs`` picks rgb and mask (``OUTPUTS``); depth is always returned.
        ``window`` (u0, v0, w, h) [px] renders only that part of the image (the same
        pixels a full frame has there, less noise draws), its K the window's; rays are
        cast for it alone.

        The same as ``finish(cast_scene(pose, window), rng, outputs)``: the scene's cast
        (the drone pose alone decides it) may run elsewhere (``RenderProcess.submit_cast``)
        before the car's pose is known.

        ``binning=b`` (> 1): the frame read out binned b x b, as a sensor's binning mode
        gives it: one ray through the centre of each b x b block, the depth noise of the
        block's mean (sigma / b: b^2 independent pixels), each block's value repeated
        over its pixels. Same size and K as the full frame, 1 / b^2 of the rays. Whole
        frames without the car only (what a mapping flight reads); the colour is the
        block centre's, its sensor noise also sigma / b."""
        if binning != 1:
            return self._render_binned(pose, rng, tuple(outputs), window, binning)
        return self.finish(self.cast_scene(pose, window), rng, outputs)

    def _render_binned(self, pose: camera.Pose, rng, outputs: tuple, window, b) -> Frame:
        cfg = self.config
        if not isinstance(b, int) or b < 1 or cfg.width % b or cfg.height % b:
            raise ValueError(f"binning: {b!r} must be a positive integer that divides the "
                             f"frame's {cfg.width}x{cfg.height}")  # fmt: skip
        check_outputs(outputs)
        if window is not None or self.car is not None:
            raise ValueError("binning: whole frames, no car (window=None, set_car(None))")
        rng = self._rng if rng is None else _as_rng(rng)
        T_world_cam, T_cam_world, K, _ = self._view(pose, None)
        Kb = K.copy()
        Kb[:2] /= b  # pixel centres at +0.5 (camera.py): block j's centre is pixel b j + b / 2
        rays = self._rays(T_cam_world, Kb, None, b)
        hit = self._scene.cast_rays(rays, nthreads=self.cast_threads)
        t = hit["t_hit"].numpy()
        tri = (np.minimum(hit["primitive_ids"].numpy(), self._miss)
               if "mask" in outputs or "rgb" in outputs else None)  # fmt: skip
        depth, mask = self._depth_and_mask(t, tri, rng, outputs, 1.0 / b)
        rgb = None
        if "rgb" in outputs:
            rgb = self._shade_rgb(rays.numpy(), t, np.isfinite(t), tri, rng, 1.0 / b)
        elif "rgb_noise" in outputs:
            self._skip_rgb_noise(t, rng)

        def full(a):
            return None if a is None else np.repeat(np.repeat(a, b, axis=0), b, axis=1)

        return Frame(depth=full(depth), rgb=full(rgb), mask=full(mask), K=K.copy(), pose=pose,
                     T_world_cam=T_world_cam, car=None, look=cfg.look)  # fmt: skip

    def _view(self, pose: camera.Pose, window):
        """(T_world_cam, T_cam_world, K, window) of a frame or window from ``pose``."""
        T_world_cam = camera.world_from_camera(pose)
        T_cam_world = camera.invert_transform(T_world_cam)
        K = self.K
        if window is not None:
            window, K = camera.window_intrinsics(window, self.K, self.config.width,
                                                 self.config.height)  # fmt: skip
        return T_world_cam, T_cam_world, K, window

    def _rays(self, T_cam_world, K, window, binning: int = 1):
        """The frame's (or window's, or binned frame's: K then the blocks') rays, (H, W, 6)
        Open3D tensor."""
        cfg = self.config
        W, H = (cfg.width // binning, cfg.height // binning) if window is None else window[2:]
        whole = window is None and binning == 1
        return o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            intrinsic_matrix=self._K_o3d if whole else o3d.core.Tensor(K),
            extrinsic_matrix=o3d.core.Tensor(T_cam_world),
            width_px=W,
            height_px=H,
        )

    def cast_scene(self, pose: camera.Pose, window=None) -> SceneCast:
        """The world's part of a frame (no car, no noise): z-depth and hit triangles."""
        _, T_cam_world, K, window = self._view(pose, window)
        rays = self._rays(T_cam_world, K, window)
        hit = self._scene.cast_rays(rays, nthreads=self.cast_threads)
        t = hit["t_hit"].numpy()  # (H, W) float32 z-depth, inf = miss
        tri = np.minimum(hit["primitive_ids"].numpy(), self._miss)  # (H, W) table rows
        return SceneCast(t=t, tri=tri, pose=pose, window=window, rays=rays)

    def finish(self, cast: SceneCast, rng=None, outputs=IMAGES) -> Frame:
        """A frame from the scene's cast: the car (at its pose now), depth range, noise,
        mask and colour. ``cast`` is consumed (its arrays are written in place)."""
        outputs = tuple(outputs)
        check_outputs(outputs)
        rng = self._rng if rng is None else _as_rng(rng)
        cfg = self.config
        T_world_cam, T_cam_world, K, window = self._view(cast.pose, cast.window)
        rays = cast.rays
        if rays is None and (self.car is not None or "rgb" in outputs):
            rays = self._rays(T_cam_world, K, window)  # the same rays the cast had
        t, tri = cast.t, cast.tri
        n_car = self._cast_car(rays, T_cam_world, t, tri, K)

        finite = np.isfinite(t)
        depth, mask = self._depth_and_mask(t, tri, rng, outputs)
        rgb = None
        if "rgb" in outputs:
            rgb = self._shade_rgb(rays.numpy(), t, finite, tri, rng)
        elif "rgb_noise" in outputs:
            self._skip_rgb_noise(t, rng)
        return Frame(
            depth=depth,
            rgb=rgb,
            mask=mask,
            K=K.copy(),
            pose=cast.pose,
            T_world_cam=T_world_cam,
            car=self.car,
            look=cfg.look,
            car_pixels_unoccluded=n_car,
            window=window,
        )

    def _cast_car(self, rays, T_cam_world, t: np.ndarray, tri: np.ndarray, K) -> int:
        """Cast the car's rays in its window and keep the nearer hit in ``t``/``tri`` (in place).

        Returns the number of in-image car pixels that nothing would hide."""
        if self.car is None:
            return 0
        win = self._car_window(T_cam_world, K, t.shape[1], t.shape[0])
        if win is None:
            return 0
        u0, u1, v0, v1 = win
        sub = rays.numpy()[v0:v1, u0:u1]  # (h, w, 6) world origin + direction
        T_body_world = camera.invert_transform(self.car.world_from_body()).astype(np.float32)
        R, tr = T_body_world[:3, :3], T_body_world[:3, 3]
        body = np.empty(sub.shape, dtype=np.float32)
        body[..., :3] = sub[..., :3] @ R.T + tr
        body[..., 3:] = sub[..., 3:] @ R.T  # same length: t_hit stays the z-depth
        hit = self._car_scene.cast_rays(o3d.core.Tensor(body), nthreads=self.cast_threads)
        tc = hit["t_hit"].numpy()
        closer = tc < t[v0:v1, u0:u1]
        t[v0:v1, u0:u1][closer] = tc[closer]
        tri[v0:v1, u0:u1][closer] = hit["primitive_ids"].numpy()[closer] + self._car_offset
        return int(np.count_nonzero(np.isfinite(tc)))

    def _depth_and_mask(self, t, tri, rng, outputs: tuple, sigma_scale: float = 1.0):
        """(depth (H, W) float32 [m] in range with noise, mask or None) of a cast's hits."""
        depth = np.where(t <= self.config.max_range_m, t, np.float32(0.0))  # inf > max_range
        depth = depth_noise(depth, self.config.noise, self._stereo_k, rng, sigma_scale)
        return depth, (np.take(self._sem, tri) if "mask" in outputs else None)

    def _skip_rgb_noise(self, t: np.ndarray, rng) -> None:
        """Draw the colour noise ``_shade_rgb`` would draw for a cast ``t`` and drop it."""
        if self.config.rgb_noise_sigma > 0:
            uniform_u8(rng, t.shape + (3,))

    def _shade_rgb(self, rays: np.ndarray, t, finite, tri, rng,
                   sigma_scale: float = 1.0) -> np.ndarray:  # fmt: skip
        """(H, W, 3) uint8: shaded colour of the hit triangle * world texture + sensor noise
        (``rgb_noise_sigma`` times ``sigma_scale``)."""
        cfg = self.config
        rgb = np.take(self._colour, tri, axis=0)  # (H, W, 3) [8-bit units + 0.5]
        if self._textured:
            tt = np.where(finite, t, np.float32(0.0))  # misses have gain 0: any point will do
            tex = world_texture(rays, tt, cfg.texture_cell_m, cfg.texture_seed)  # (H, W)
            tex *= np.take(self._gain, tri)
            tex += np.float32(1.0)
            rgb *= tex[..., None]
        if cfg.rgb_noise_sigma > 0:
            noise = np.take(self._rgb_noise_table, uniform_u8(rng, rgb.shape))
            rgb += noise if sigma_scale == 1.0 else noise * np.float32(sigma_scale)
        return np.clip(rgb, 0.0, 255.0, out=rgb).astype(np.uint8)  # truncation rounds
