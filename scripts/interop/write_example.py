#!/usr/bin/env python3
"""A minimal converter: writes a stalefusion log from plain arrays with the PyPI `mcap` writer
and the published `foxglove-schemas-protobuf` classes.

Usage: write_example.py <out.mcap>

Start from this when converting your own fleet's data (docs/log-format.md, "Converting your own
fleet's data"): replace the made-up arrays in `main` with your recordings. The Rust test
crates/logs/tests/interop.rs runs it and reads the result with `LogReader`, so this file is
checked to produce a valid log.
"""

import io
import sys

import numpy as np
from google.protobuf import descriptor_pb2
from mcap.writer import CompressionType, Writer
from PIL import Image

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

T0 = 1_700_000_000_000_000_000  # ns; any epoch whose seconds fit in u32
MS = 1_000_000

F32 = PackedElementField.FLOAT32
U16 = PackedElementField.UINT16
LIDAR_FIELDS = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("t", 16, F32), ("ring", 20, U16)]
RADAR_FIELDS = [(n, 4 * i, F32) for i, n in enumerate(["x", "y", "z", "rcs", "snr", "doppler", "doppler_interval", "t"])]


def file_descriptor_set(cls):
    """The schema record's data: a FileDescriptorSet with the message's file and its imports."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen = set()

    def add(fd):
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(cls.DESCRIPTOR.file)
    return fds.SerializeToString()


class LogOut:
    """Registers one channel per topic on first use and writes protobuf messages."""

    def __init__(self, path):
        self.f = open(path, "wb")
        self.w = Writer(self.f, compression=CompressionType.ZSTD, chunk_size=1 << 20)
        self.w.start(profile="stalefusion", library="write_example.py")
        self.schemas, self.channels = {}, {}

    def write(self, topic, msg, publish_time, log_time):
        cls = type(msg)
        if cls not in self.schemas:
            self.schemas[cls] = self.w.register_schema(
                name=cls.DESCRIPTOR.full_name, encoding="protobuf", data=file_descriptor_set(cls)
            )
        if topic not in self.channels:
            self.channels[topic] = self.w.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=self.schemas[cls]
            )
        # publish_time = capture time, log_time = arrival time at the perception computer.
        self.w.add_message(self.channels[topic], log_time=log_time, data=msg.SerializeToString(),
                           publish_time=publish_time)

    def metadata(self, name, kv):
        self.w.add_metadata(name, {k: str(v) for k, v in kv.items()})

    def finish(self):
        self.w.finish()
        self.f.close()


def transform(t, parent, child, xyz, quat_xyzw):
    m = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    m.timestamp.FromNanoseconds(t)
    m.translation.x, m.translation.y, m.translation.z = xyz
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = quat_xyzw
    return m


def point_cloud(t, frame_id, fields, stride, columns):
    """Packs per-point columns (dict name -> array) little-endian at the fields' offsets."""
    dtype = np.dtype({
        "names": [f[0] for f in fields],
        "formats": ["<u2" if f[2] == U16 else "<f4" for f in fields],
        "offsets": [f[1] for f in fields],
        "itemsize": stride,
    })
    n = len(next(iter(columns.values())))
    arr = np.zeros(n, dtype=dtype)
    for name, values in columns.items():
        arr[name] = values
    pc = PointCloud(frame_id=frame_id, point_stride=stride, data=arr.tobytes())
    pc.timestamp.FromNanoseconds(t)
    pc.pose.orientation.w = 1.0  # points are in the sensor frame: identity pose
    for name, offset, typ in fields:
        pc.fields.add(name=name, offset=offset, type=typ)
    return pc


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    out = LogOut(sys.argv[1])
    out.metadata("stalefusion.segment", {"source": "write_example.py"})

    # Camera: 64x32, pinhole, rolling shutter 25 us per row, 8 ms exposure.
    width, height, fx, cx, cy = 64, 32, 40.0, 32.0, 16.0
    out.metadata("stalefusion.camera.front", {"row_time_s": 2.5e-05, "exposure_s": 0.008})
    cal = CameraCalibration(frame_id="cam_front", width=width, height=height, distortion_model="plumb_bob",
                            D=[0.0] * 5, K=[fx, 0, cx, 0, fx, cy, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                            P=[fx, 0, cx, 0, 0, fx, cy, 0, 0, 0, 1, 0])
    cal.timestamp.FromNanoseconds(T0)
    out.write("/cam_front/camera_info", cal, T0, T0)

    # Static extrinsics ego <- sensor (timestamp 0). The camera frame is OpenCV: z forward
    # (= ego x), x right (= ego -y), y down (= ego -z).
    for child, xyz, q in [("lidar_top", (1.2, 0.0, 1.8), (0, 0, 0, 1)),
                          ("radar_front", (3.5, 0.0, 0.5), (0, 0, 0, 1)),
                          ("cam_front", (1.5, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))]:
        out.write("/tf", transform(0, "ego", child, xyz, q), 0, T0)

    # Ego poses world <- ego at 100 Hz (here: 10 m/s along x, yaw 0.1 rad/s).
    for k in range(31):
        t = T0 + k * 10 * MS
        s = k * 0.01
        yaw = 0.1 * s
        out.write("/tf", transform(t, "world", "ego", (10.0 * s, 0.0, 0.0), (0, 0, np.sin(yaw / 2), np.cos(yaw / 2))),
                  t, t + 2 * MS)

    for k in (1, 2):
        t_l = T0 + k * 100 * MS  # sweep time = last point's capture time
        n = 100
        i = np.arange(n)
        lidar = point_cloud(t_l, "lidar_top", LIDAR_FIELDS, 22, {
            "x": 5.0 + 0.5 * i, "y": np.full(n, float(k)), "z": np.zeros(n), "intensity": np.full(n, 0.5),
            "t": -0.1 * (n - 1 - i) / n,  # seconds relative to t_l, <= 0
            "ring": i % 32,
        })
        out.write("/lidar_top", lidar, t_l, t_l + 30 * MS)

        t_c = t_l - 25 * MS  # first row stops exposing
        jpeg = io.BytesIO()
        Image.new("RGB", (width, height), (40 * k, 100, 200)).save(jpeg, format="JPEG", quality=90)
        img = CompressedImage(frame_id="cam_front", format="jpeg", data=jpeg.getvalue())
        img.timestamp.FromNanoseconds(t_c)
        out.write("/cam_front/image", img, t_c, t_c + 60 * MS)

        labels = SceneUpdate()
        d = labels.deletions.add(type=1)  # ALL: show only the current boxes in Foxglove
        d.timestamp.FromNanoseconds(t_l)
        e = labels.entities.add(frame_id="world", id="7")
        e.timestamp.FromNanoseconds(t_l)
        for key, value in [("class", "Car"), ("track_id", "7"), ("vx", "8.5"), ("vy", "0"), ("vz", "0")]:
            e.metadata.append(KeyValuePair(key=key, value=value))
        cube = e.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = 20.0 + k, 3.0, 0.8
        cube.pose.orientation.w = 1.0
        cube.size.x, cube.size.y, cube.size.z = 4.5, 1.9, 1.6
        out.write("/labels", labels, t_l, t_l)

    for k in range(3):
        t_r = T0 + 30 * MS + k * 70 * MS  # scan time = newest point
        radar = point_cloud(t_r, "radar_front", RADAR_FIELDS, 32, {
            "x": [30.0, 40.0], "y": [1.0, -2.0], "z": [0.5, 0.5], "rcs": [10.0, 3.0], "snr": [20.0, 12.0],
            "doppler": [-4.0, 1.5], "doppler_interval": [40.0, 40.0], "t": [0.0, -0.02],
        })
        out.write("/radar_front", radar, t_r, t_r + 15 * MS)

    out.finish()


if __name__ == "__main__":
    main()
