#!/usr/bin/env python3
"""Reads a stalefusion log with an independent reader and checks it against expectations.

Usage: read_log.py <file.mcap> <expect.json>

The log is read with the PyPI `mcap` package and every message is decoded with the published
`foxglove-schemas-protobuf` classes (not with the schemas embedded in the file), so this checks
that the Rust writer produces what any Foxglove tool reads. Point clouds are decoded with numpy
from their declared fields, JPEGs with Pillow. Besides the expectations in the JSON (written by
crates/logs/tests/interop.rs), every message is checked against the layout's timestamp rules.
Exits 1 listing every mismatch, 0 when all is well.
"""

import io
import json
import sys
import zlib
from collections import Counter

import numpy as np
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from PIL import Image

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

CLASSES = {
    "foxglove.PointCloud": PointCloud,
    "foxglove.CompressedImage": CompressedImage,
    "foxglove.CameraCalibration": CameraCalibration,
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.SceneUpdate": SceneUpdate,
}

# PackedElementField.NumericType -> numpy little-endian dtype.
NUMPY_TYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}
TYPE_NAMES = {3: "UINT16", 7: "FLOAT32"}

errors = []


def check(cond, what):
    if not cond:
        errors.append(what)
    return cond


def nanos(ts):
    return ts.seconds * 1_000_000_000 + ts.nanos


def cloud_array(pc):
    """The cloud's points as a numpy structured array, from its declared fields."""
    dtype = np.dtype(
        {
            "names": [f.name for f in pc.fields],
            "formats": [NUMPY_TYPES[f.type] for f in pc.fields],
            "offsets": [f.offset for f in pc.fields],
            "itemsize": pc.point_stride,
        }
    )
    return np.frombuffer(pc.data, dtype=dtype)


def check_cloud(topic, pc, exp):
    fields = [(f.name, f.offset, TYPE_NAMES.get(f.type, str(f.type))) for f in pc.fields]
    check(fields == [tuple(f) for f in exp["fields"]], f"{topic}: fields {fields} != {exp['fields']}")
    check(pc.point_stride == exp["point_stride"], f"{topic}: point_stride {pc.point_stride}")
    pts = cloud_array(pc)
    check(len(pts) == exp["num_points"], f"{topic}: {len(pts)} points, expected {exp['num_points']}")
    for index, values in exp["points"].items():
        i = int(index)
        if not check(i < len(pts), f"{topic}: no point {i}"):
            continue
        for name, want in values.items():
            got = pts[i][name]
            # JSON holds the shortest decimal of the f32 (or the integer); compare in the field's type.
            want = np.array(want, dtype=got.dtype)
            check(got == want, f"{topic}: point {i} {name} = {got!r}, expected {want!r}")


def check_message_rules(topic, schema_name, msg, message):
    """Timestamp rules of docs/log-format.md, for every message."""
    if schema_name == "foxglove.SceneUpdate":
        stamps = [nanos(e.timestamp) for e in msg.entities] + [nanos(d.timestamp) for d in msg.deletions]
    else:
        stamps = [nanos(msg.timestamp)]
    for s in stamps:
        check(s == message.publish_time, f"{topic}: timestamp {s} != publish_time {message.publish_time}")
    check(message.log_time >= message.publish_time,
          f"{topic}: log_time {message.log_time} before publish_time {message.publish_time}")
    if schema_name == "foxglove.PointCloud":
        pts = cloud_array(msg)
        t = pts["t"][np.isfinite(pts["t"])]
        check(bool(np.all(t <= 0)), f"{topic}: point times after the message timestamp")
        check(len(msg.data) == len(pts) * msg.point_stride, f"{topic}: data length")


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    path, expect_path = sys.argv[1], sys.argv[2]
    with open(expect_path) as f:
        expect = json.load(f)

    counts = Counter()
    schemas = {}
    first = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        check(header.profile == expect["profile"], f"profile {header.profile!r}")
        summary = reader.get_summary()
        check(summary is not None and summary.statistics is not None, "no summary statistics")
        check(len(summary.chunk_indexes) > 0, "no chunk indexes")
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            counts[topic] += 1
            if topic not in schemas:
                schemas[topic] = schema.name
                check(schema.encoding == "protobuf", f"{topic}: schema encoding {schema.encoding}")
                check(channel.message_encoding == "protobuf", f"{topic}: message encoding")
                # The embedded schema is a FileDescriptorSet defining the named message.
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                defined = {f"{fd.package}.{m.name}" for fd in fds.file for m in fd.message_type}
                check(schema.name in defined, f"{topic}: schema data does not define {schema.name}")
            cls = CLASSES.get(schema.name)
            if not check(cls is not None, f"{topic}: unexpected schema {schema.name}"):
                continue
            msg = cls.FromString(message.data)
            check_message_rules(topic, schema.name, msg, message)
            if topic not in first:
                first[topic] = (msg, message)
        stats = summary.statistics
        for cid, n in stats.channel_message_counts.items():
            t = summary.channels[cid].topic
            check(counts[t] == n, f"{t}: statistics say {n} messages, read {counts[t]}")
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}

    want_topics = expect["topics"]
    check(sorted(counts) == sorted(want_topics), f"topics {sorted(counts)} != {sorted(want_topics)}")
    for topic, exp in want_topics.items():
        check(counts[topic] == exp["count"], f"{topic}: {counts[topic]} messages, expected {exp['count']}")
        check(schemas.get(topic) == exp["schema"], f"{topic}: schema {schemas.get(topic)}, expected {exp['schema']}")

    for name, kv in expect["metadata"].items():
        check(metadata.get(name) == kv, f"metadata {name}: {metadata.get(name)} != {kv}")

    for topic, exp in expect["first"].items():
        if not check(topic in first, f"{topic}: no message"):
            continue
        msg, message = first[topic]
        check(message.publish_time == exp["publish_time"], f"{topic}: publish_time {message.publish_time}")
        check(message.log_time == exp["log_time"], f"{topic}: log_time {message.log_time}")
        kind = exp["kind"]
        if kind in ("lidar", "radar"):
            check(msg.frame_id == exp["frame_id"], f"{topic}: frame_id {msg.frame_id}")
            check_cloud(topic, msg, exp)
        elif kind == "image":
            check(msg.frame_id == exp["frame_id"], f"{topic}: frame_id {msg.frame_id}")
            check(msg.format == "jpeg", f"{topic}: format {msg.format}")
            check(zlib.crc32(msg.data) == exp["crc32"], f"{topic}: JPEG bytes differ")
            img = Image.open(io.BytesIO(msg.data))
            check(img.format == "JPEG", f"{topic}: Pillow sees {img.format}")
            check(img.size == (exp["width"], exp["height"]), f"{topic}: size {img.size}")
            mean = np.asarray(img.convert("RGB"), dtype=np.float64).reshape(-1, 3).mean(axis=0)
            diff = np.abs(mean - np.array(exp["mean_rgb"])).max()
            check(diff <= exp["mean_tolerance"], f"{topic}: mean RGB {mean} vs {exp['mean_rgb']}")
        elif kind == "camera_info":
            for key in ("width", "height", "distortion_model", "frame_id"):
                check(getattr(msg, key) == exp[key], f"{topic}: {key} {getattr(msg, key)!r}")
            check(list(msg.K) == exp["K"], f"{topic}: K {list(msg.K)}")
            check(list(msg.P) == exp["P"], f"{topic}: P {list(msg.P)}")
            check(list(msg.R) == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], f"{topic}: R {list(msg.R)}")
        elif kind == "tf":
            check((msg.parent_frame_id, msg.child_frame_id) == (exp["parent"], exp["child"]),
                  f"{topic}: frames {msg.parent_frame_id} <- {msg.child_frame_id}")
            tr = [msg.translation.x, msg.translation.y, msg.translation.z]
            rot = [msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w]
            check(tr == exp["translation"], f"{topic}: translation {tr}")
            check(rot == exp["rotation"], f"{topic}: rotation {rot}")
        elif kind == "labels":
            got = []
            for e in msg.entities:
                c = e.cubes[0]
                got.append({
                    "id": e.id,
                    "frame_id": e.frame_id,
                    "metadata": {kv.key: kv.value for kv in e.metadata},
                    "position": [c.pose.position.x, c.pose.position.y, c.pose.position.z],
                    "size": [c.size.x, c.size.y, c.size.z],
                })
            check(got == exp["entities"], f"{topic}: entities {got} != {exp['entities']}")
        else:
            check(False, f"{topic}: unknown kind {kind}")

    if errors:
        print(f"{path}: {len(errors)} mismatch(es):", file=sys.stderr)
        for e in errors:
            print(f"  - {e}", file=sys.stderr)
        sys.exit(1)
    print(f"{path}: OK, {sum(counts.values())} messages on {len(counts)} topics")


if __name__ == "__main__":
    main()
