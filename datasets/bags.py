"""ROS 2 bags (rosbag2, MCAP storage) in and out, with standard message types.

Writing: ``BagWriter`` records a run for ``ros2 bag play``, Foxglove and RViz: the drone
camera (``sensor_msgs/msg/CompressedImage`` RGB, ``sensor_msgs/msg/Image`` depth as 16UC1
millimetres, ``sensor_msgs/msg/CameraInfo`` from the real intrinsics), ``tf2_msgs/msg/TFMessage``
for the map -> drone/car frames, detections as ``visualization_msgs/msg/ImageMarker``
(rosbags' ROS 2 Humble type store has no ``vision_msgs``), paths as ``nav_msgs/msg/Path``
and scalars as ``std_msgs/msg/Float64``. Stamps come from the simulation clock.

Reading: ``read_frames`` yields the images (and the depth of a matching topic) of a
rosbag2 folder or a ROS 1 ``.bag`` with rosbags' ``AnyReader``: no ROS install needed.

A bag is written under ``.<folder>.partial/`` beside its final place and moved to
``<folder>`` when closed, so a run that dies leaves no half-written bag under the final name.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

MAP_FRAME = "map"
CAMERA_FRAME = "drone/camera_optical"
TOPIC_RGB = "/drone/camera/image/compressed"
TOPIC_DEPTH = "/drone/camera/depth"
TOPIC_INFO = "/drone/camera/camera_info"
TOPIC_DETECTIONS = "/drone/camera/detections"
TOPIC_TF = "/tf"
DEPTH_SCALE_MM = 1000.0  # 16UC1 depth: millimetres, 0 = no return
JPEG_QUALITY = 90


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes of an RGB (H, W, 3) uint8 image."""
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])  # fmt: skip
    if not ok:
        raise RuntimeError("bag: JPEG encoding of a camera frame failed")
    return jpg.tobytes()


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth [m] (0 or NaN: no return) as uint16 millimetres, clipped to 65.535 m."""
    mm = np.clip(np.nan_to_num(depth, nan=0.0) * DEPTH_SCALE_MM, 0, 65535)
    return np.round(mm).astype(np.uint16)


class BagError(ValueError):
    """A bag that cannot be read as asked (missing topic, unknown encoding)."""


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _stamp_ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def quaternion_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3x3 rotation matrix (scipy's convention, w last as in ROS)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    return float(x), float(y), float(z), float(w)


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """4x4 world-from-body transform of a pose on the ground plane's axes (roll = pitch = 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (x, y, z)
    return T


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str


class BagWriter:
    """Write one run into a rosbag2 folder with MCAP storage.

    Topics are created on first use; ``scalar(t, "/car/cmd/steering", v)`` makes a
    ``std_msgs/msg/Float64`` topic, ``path(t, "/map/centerline", xyz)`` a ``nav_msgs/msg/Path``.
    """

    def __init__(self, folder: str | Path, replace: bool = False):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.folder = Path(folder)
        self.replace = replace  # an existing bag there is swapped out once this one is whole
        if self.folder.exists() and not replace:
            raise FileExistsError(f"bag {self.folder}: already exists (choose a new --out)")
        self._scratch = self.folder.with_name(f".{self.folder.name}.partial")
        if self._scratch.exists():
            shutil.rmtree(self._scratch)
        self._scratch.mkdir(parents=True)
        self._partial = self._scratch / self.folder.name  # the .mcap is named after it
        self.ts = _typestore()
        self._writer = Writer(self._partial, version=8, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self._closed = False

    # ------------------------------------------------------------------ plumbing
    def _write(self, topic: str, msgtype: str, t: float, msg) -> None:
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.ts)
            self._connections[topic] = conn
        self._writer.write(conn, _stamp_ns(t), self.ts.serialize_cdr(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _header(self, t: float, frame_id: str):
        ns = _stamp_ns(t)
        Time = self.ts.types["builtin_interfaces/msg/Time"]
        Header = self.ts.types["std_msgs/msg/Header"]
        return Header(
            stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame_id
        )

    def _pose(self, T: np.ndarray):
        Pose = self.ts.types["geometry_msgs/msg/Pose"]
        Point = self.ts.types["geometry_msgs/msg/Point"]
        Quaternion = self.ts.types["geometry_msgs/msg/Quaternion"]
        qx, qy, qz, qw = quaternion_from_matrix(T[:3, :3])
        return Pose(
            position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=Quaternion(x=qx, y=qy, z=qz, w=qw),
        )

    # ------------------------------------------------------------------ messages
    def camera(
        self,
        t: float,
        rgb: np.ndarray | None,
        depth: np.ndarray | None,
        K: np.ndarray,
        T_world_cam: np.ndarray | None = None,
    ) -> None:
        """One camera frame: RGB (H, W, 3) uint8, depth (H, W) [m], its intrinsics K; with
        ``T_world_cam`` (4x4, OpenCV camera frame) also the map -> camera transform."""
        jpeg = None
        if rgb is not None:
            jpeg = encode_jpeg(rgb)
        depth_mm = None if depth is None else depth_to_mm(depth)
        self.camera_encoded(t, jpeg, depth_mm, K, (rgb if rgb is not None else depth).shape[:2],
                            T_world_cam)  # fmt: skip

    def camera_encoded(
        self,
        t: float,
        jpeg: bytes | None,
        depth_mm: np.ndarray | None,
        K: np.ndarray,
        shape: tuple[int, int],
        T_world_cam: np.ndarray | None = None,
    ) -> None:
        """``camera`` for a frame already encoded: JPEG bytes and (H, W) uint16 [mm] depth
        of ``shape`` (H, W)."""
        h, w = int(shape[0]), int(shape[1])
        if jpeg is not None:
            Msg = self.ts.types["sensor_msgs/msg/CompressedImage"]
            msg = Msg(
                header=self._header(t, CAMERA_FRAME),
                format="jpeg",
                data=np.frombuffer(jpeg, np.uint8),
            )
            self._write(TOPIC_RGB, Msg.__msgtype__, t, msg)
        if depth_mm is not None:
            mm = np.ascontiguousarray(depth_mm.astype("<u2"))
            Img = self.ts.types["sensor_msgs/msg/Image"]
            msg = Img(
                header=self._header(t, CAMERA_FRAME),
                height=h,
                width=w,
                encoding="16UC1",
                is_bigendian=0,
                step=2 * w,
                data=mm.view(np.uint8).reshape(-1),
            )
            self._write(TOPIC_DEPTH, Img.__msgtype__, t, msg)
        self._camera_info(t, K, w, h)
        if T_world_cam is not None:
            self.transforms(t, {CAMERA_FRAME: (MAP_FRAME, T_world_cam)})

    def _camera_info(self, t: float, K: np.ndarray, w: int, h: int) -> None:
        Info = self.ts.types["sensor_msgs/msg/CameraInfo"]
        Roi = self.ts.types["sensor_msgs/msg/RegionOfInterest"]
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        P = np.zeros((3, 4))
        P[:, :3] = K
        msg = Info(
            header=self._header(t, CAMERA_FRAME),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=K.reshape(-1).copy(),
            r=np.eye(3).reshape(-1),
            p=P.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        self._write(TOPIC_INFO, Info.__msgtype__, t, msg)

    def transforms(self, t: float, frames: dict[str, tuple[str, np.ndarray]]) -> None:
        """``{child: (parent, T_parent_child 4x4)}`` as one ``/tf`` message."""
        TF = self.ts.types["tf2_msgs/msg/TFMessage"]
        Stamped = self.ts.types["geometry_msgs/msg/TransformStamped"]
        Transform = self.ts.types["geometry_msgs/msg/Transform"]
        Vector3 = self.ts.types["geometry_msgs/msg/Vector3"]
        Quaternion = self.ts.types["geometry_msgs/msg/Quaternion"]
        out = []
        for child, (parent, T) in frames.items():
            T = np.asarray(T, dtype=float)
            qx, qy, qz, qw = quaternion_from_matrix(T[:3, :3])
            out.append(
                Stamped(
                    header=self._header(t, parent),
                    child_frame_id=child,
                    transform=Transform(
                        translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
                    ),
                )
            )
        self._write(TOPIC_TF, TF.__msgtype__, t, TF(transforms=out))

    def detections(
        self, t: float, corners: np.ndarray, headings: np.ndarray, topic: str = TOPIC_DETECTIONS
    ) -> None:
        """Detected cars on the camera image: ``corners`` (N, 4, 2) [px] of each oriented box
        and ``headings`` (N,) [rad] in the image (x right, y up); one ``ImageMarker`` a car
        (a closed LINE_STRIP) and one for its heading (a LINE_LIST from the centre)."""
        Marker = self.ts.types["visualization_msgs/msg/ImageMarker"]
        Point = self.ts.types["geometry_msgs/msg/Point"]
        Color = self.ts.types["std_msgs/msg/ColorRGBA"]
        Duration = self.ts.types["builtin_interfaces/msg/Duration"]
        green = Color(r=0.1, g=1.0, b=0.2, a=1.0)
        header = self._header(t, CAMERA_FRAME)
        for i, (box, heading) in enumerate(zip(corners, headings, strict=True)):
            ring = [Point(x=float(u), y=float(v), z=0.0) for u, v in list(box) + [box[0]]]
            centre = np.mean(box, axis=0)
            reach = 0.5 * float(np.max(np.linalg.norm(box - centre, axis=1)))
            tip = centre + reach * np.array([math.cos(heading), -math.sin(heading)])
            arrow = [
                Point(x=float(centre[0]), y=float(centre[1]), z=0.0),
                Point(x=float(tip[0]), y=float(tip[1]), z=0.0),
            ]
            for k, (kind, points) in enumerate(
                ((Marker.LINE_STRIP, ring), (Marker.LINE_LIST, arrow))
            ):
                msg = Marker(
                    header=header,
                    ns="car",
                    id=2 * i + k,
                    type=kind,
                    action=Marker.ADD,
                    position=Point(x=0.0, y=0.0, z=0.0),
                    scale=2.0,
                    outline_color=green,
                    filled=0,
                    fill_color=Color(r=0.0, g=0.0, b=0.0, a=0.0),
                    lifetime=Duration(sec=0, nanosec=100_000_000),
                    points=points,
                    outline_colors=[],
                )
                self._write(topic, Marker.__msgtype__, t, msg)

    def path(self, t: float, topic: str, xyz: np.ndarray, frame_id: str = MAP_FRAME) -> None:
        """A polyline (N, 2 or 3) [m] in the map frame as ``nav_msgs/msg/Path``."""
        Path_ = self.ts.types["nav_msgs/msg/Path"]
        PoseStamped = self.ts.types["geometry_msgs/msg/PoseStamped"]
        xyz = np.asarray(xyz, dtype=float)
        if xyz.shape[1] == 2:
            xyz = np.column_stack([xyz, np.zeros(len(xyz))])
        header = self._header(t, frame_id)
        poses = [PoseStamped(header=header, pose=self._pose(pose_matrix(*p, 0.0))) for p in xyz]
        self._write(topic, Path_.__msgtype__, t, Path_(header=header, poses=poses))

    def scalar(self, t: float, topic: str, value: float) -> None:
        """One plottable number (``std_msgs/msg/Float64``)."""
        F64 = self.ts.types["std_msgs/msg/Float64"]
        self._write(topic, F64.__msgtype__, t, F64(data=float(value)))

    def close(self) -> Path:
        """Finish the bag and move it to its final name."""
        if not self._closed:
            self._writer.close()
            self._closed = True
            old = self._scratch / "old"
            if self.folder.exists():  # replace=True: the old bag goes only now
                self.folder.rename(old)
            self._partial.rename(self.folder)
            shutil.rmtree(self._scratch)
        return self.folder

    def abort(self) -> None:
        """Drop a bag that is not to be kept."""
        if not self._closed:
            self._writer.close()
            self._closed = True
            shutil.rmtree(self._scratch, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ----------------------------------------------------------------------------- reading
def bag_topics(path: str | Path) -> dict[str, str]:
    """``{topic: msgtype}`` of a rosbag2 folder or a ROS 1 ``.bag``."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=_typestore()) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def _decode_image(msg, msgtype: str, what: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) or depth [m] float32 (H, W) of an image message."""
    if msgtype.endswith("CompressedImage"):
        img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise BagError(f"{what}: a CompressedImage of format {msg.format!r} does not decode")
        if img.dtype == np.uint16:
            return img.astype(np.float32) / DEPTH_SCALE_MM
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else np.dstack([img] * 3)
    if not msgtype.endswith("/Image"):
        raise BagError(f"{what}: {msgtype} is not an image type")
    h, w, enc = int(msg.height), int(msg.width), str(msg.encoding).lower()
    raw = np.asarray(msg.data, np.uint8)
    layouts = {
        "rgb8": (np.uint8, 3),
        "bgr8": (np.uint8, 3),
        "mono8": (np.uint8, 1),
        "16uc1": (np.uint16, 1),
        "mono16": (np.uint16, 1),
        "32fc1": (np.float32, 1),
    }
    if enc not in layouts:
        raise BagError(f"{what}: image encoding {msg.encoding!r} is not one of {sorted(layouts)}")
    dtype, ch = layouts[enc]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    rows = raw.reshape(h, int(msg.step))[:, : w * ch * dt.itemsize]
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch).astype(dtype)
    if enc in ("16uc1", "mono16"):
        return img[..., 0].astype(np.float32) / DEPTH_SCALE_MM
    if enc == "32fc1":
        return np.nan_to_num(img[..., 0], nan=0.0, posinf=0.0, neginf=0.0)
    if enc == "bgr8":
        return img[..., ::-1].copy()
    return np.repeat(img, 3, axis=2) if ch == 1 else img


def read_frames(
    path: str | Path, topic: str, depth_topic: str | None = None, max_skew_s: float = 0.02
) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """(stamp [ns], RGB uint8 (H, W, 3), depth [m] or None) for each image on ``topic``;
    with ``depth_topic``, each image gets the depth message nearest in time (within
    ``max_skew_s``, else None). Stamps are the messages' header stamps."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {path}: not found")
    with AnyReader([path], default_typestore=_typestore()) as reader:
        by_topic = {c.topic: c for c in reader.connections}
        for name in (topic, depth_topic):
            if name is not None and name not in by_topic:
                raise BagError(
                    f"bag {path}: no topic {name!r}; it has: {', '.join(sorted(by_topic))}"
                )
        depths: list[tuple[int, np.ndarray]] = []
        if depth_topic is not None:
            conn = by_topic[depth_topic]
            for c, _, raw in reader.messages(connections=[conn]):
                msg = reader.deserialize(raw, c.msgtype)
                depths.append((_header_ns(msg), _decode_image(msg, c.msgtype, depth_topic)))
        stamps = np.array([s for s, _ in depths], dtype=np.int64)
        conn = by_topic[topic]
        for c, _, raw in reader.messages(connections=[conn]):
            msg = reader.deserialize(raw, c.msgtype)
            stamp = _header_ns(msg)
            rgb = _decode_image(msg, c.msgtype, topic)
            if rgb.ndim != 3:
                raise BagError(f"bag {path}: topic {topic!r} holds depth, not colour images")
            depth = None
            if len(stamps):
                k = int(np.argmin(np.abs(stamps - stamp)))
                if abs(int(stamps[k]) - stamp) <= max_skew_s * 1e9:
                    depth = depths[k][1]
            yield stamp, rgb, depth


def _header_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
