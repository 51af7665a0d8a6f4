#!/usr/bin/env python3
"""What the official nuScenes devkit makes of a dataroot, as JSON on stdout.

    nuscenes_devkit.py --dataroot DIR --version v1.0-mini

For every keyframe: the LIDAR_TOP points and each radar's points in the global frame
(`LidarPointCloud` / `RadarPointCloud` read from the files, moved by `calibrated_sensor` and
`ego_pose` as the devkit's tutorials do), and for each camera the boxes `get_sample_data`
returns (camera frame) with their corners projected by `view_points`. The Rust side
(crates/import/tests/roundtrip.rs) compares them with its own import of the same dataroot.
"""
import argparse
import json
import os

import numpy as np
from pyquaternion import Quaternion
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, view_points


def to_global(nusc, sd, pc):
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
    pc.translate(np.array(pose["translation"]))
    return pc.points[:3].T.tolist()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    args = ap.parse_args()
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    RadarPointCloud.disable_filters()  # the exported scans carry no validity states
    out = []
    for sample in nusc.sample:
        rec = {"timestamp": sample["timestamp"], "lidar": [], "radar": {}, "cameras": {}}
        for channel, token in sorted(sample["data"].items()):
            sd = nusc.get("sample_data", token)
            path = os.path.join(nusc.dataroot, sd["filename"])
            if sd["sensor_modality"] == "lidar":
                rec["lidar"] = to_global(nusc, sd, LidarPointCloud.from_file(path))
            elif sd["sensor_modality"] == "radar":
                rec["radar"][channel] = to_global(nusc, sd, RadarPointCloud.from_file(path))
            elif sd["sensor_modality"] == "camera":
                _, boxes, k = nusc.get_sample_data(token, box_vis_level=BoxVisibility.ANY)
                cam = {"timestamp": sd["timestamp"], "boxes": []}
                for b in boxes:
                    ann = nusc.get("sample_annotation", b.token)
                    uv = view_points(b.corners(), np.array(k), normalize=True)[:2]
                    cam["boxes"].append({
                        "global_center": ann["translation"],
                        "center": b.center.tolist(),
                        "hull": [float(uv[0].min()), float(uv[1].min()),
                                 float(uv[0].max()), float(uv[1].max())],
                        "velocity": nusc.box_velocity(b.token).tolist(),
                    })
                rec["cameras"][channel] = cam
        out.append(rec)
    json.dump(out, __import__("sys").stdout)


if __name__ == "__main__":
    main()
