"""What a simulated dataset holds, decoded, as per-frame digests: the golden checks' currency.

A byte digest of a whole dataroot says *that* something changed. ``dataset_content`` says *what*:
it decodes every file the simulator writes into named arrays (points, labels, poses, boxes, image
pixels, range images, ...) and keeps, per array and per frame, a short digest of the exact values
and two summary figures (element count, mean), so ``compare_content`` can name the stream, the
array and the first differing frame, and say by how much it differs.

Streams (keys of the result):

- nuScenes: ``sweeps/LIDAR_TOP`` (``points`` <np.float32: n, 5>, one frame per file in name
  order), ``samples/CAM_FRONT`` (``pixels`` <np.uint8: h, w, 3>), ``lidarseg`` (``labels``
  <np.uint8: n>), ``table/ego_pose`` (``translation``, ``rotation``, ``record``: one frame per
  record), ``maps`` (``pixels``, ``json``), ...
- Waymo: ``segment/<file>`` with one frame per record: ``pose``, ``laser/TOP/return1/range``
  <np.float32: h, w, 4>, ``camera/FRONT/pixels``, ``labels`` <np.float64: n, 10>, ``rest`` (every
  other field of the frame proto), ...
- traffic: ``traffic`` from ``traffic_content`` (``pose``, ``speed``, ``present``, ``blocker``,
  one frame per time step).

The simulator is bit-stable across x86-64 CPUs (docs/simulator.md), so every array is compared
exactly: ``TOLERANCE`` is 0 for all of them, and the summary figures only say how large a
difference is.
"""
from __future__ import annotations

import hashlib
import json
import os
import zlib
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

TOLERANCE = 0.0  # every array is compared exactly (the simulator is bit-stable)
DIGEST_CHARS = 16


@dataclass(frozen=True)
class FrameDigest:
    """One frame of one array: the digest of its exact values, its shape and mean."""

    digest: str
    shape: tuple[int, ...]
    mean: float

    def to_json(self) -> list:
        return [self.digest, list(self.shape), self.mean]

    @staticmethod
    def from_json(v: list) -> "FrameDigest":
        return FrameDigest(v[0], tuple(v[1]), float(v[2]))


def frame_digest(a) -> FrameDigest:
    """Digest of an array's dtype, shape and bytes (or of a bytes/str value)."""
    if isinstance(a, (bytes, str)):
        b = a.encode() if isinstance(a, str) else a
        return FrameDigest(hashlib.sha256(b).hexdigest()[:DIGEST_CHARS], (len(b),), 0.0)
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    mean = float(np.mean(a, dtype=np.float64)) if a.size and a.dtype.kind in "fiub" else 0.0
    return FrameDigest(h.hexdigest()[:DIGEST_CHARS], a.shape, mean)


Content = dict  # {stream: {array: [FrameDigest per frame]}}, plus {stream: {"_frames": [names]}}


class Collector:
    """Builds a :data:`Content`: ``add(stream, frame name, {array: value})`` frame by frame, then
    ``result()`` (an array missing from some frames is None there)."""

    def __init__(self):
        self.arrays: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.frames: dict[str, list[str]] = defaultdict(list)

    def add(self, stream: str, frame: str, arrays: dict) -> None:
        self.frames[stream].append(frame)
        n = len(self.frames[stream])
        for name, value in arrays.items():
            col = self.arrays[stream][name]
            col.extend([None] * (n - 1 - len(col)))  # an array missing in earlier frames
            col.append(frame_digest(value))

    def result(self) -> Content:
        out = {}
        for stream, frames in self.frames.items():
            arrs = {k: v + [None] * (len(frames) - len(v)) for k, v in self.arrays[stream].items()}
            out[stream] = {"_frames": list(frames), **arrs}
        return out


def _decode_image(data: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("undecodable image")
    return img


def _json_records(stream: str, obj, col: Collector) -> None:
    if isinstance(obj, list) and all(isinstance(r, dict) for r in obj):
        for i, rec in enumerate(obj):
            arrays = {"record": json.dumps(rec, sort_keys=True)}
            for key, v in rec.items():  # numeric fields as arrays: their means say how far
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    arrays[key] = np.asarray([v], np.float64)
                elif isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
                    arrays[key] = np.asarray(v, np.float64)
            col.add(stream, rec.get("token", str(i)), arrays)
    else:
        col.add(stream, "json", {"json": json.dumps(obj, sort_keys=True)})


def _nuscenes_file(root: str, rel: str, col: Collector) -> None:
    path = os.path.join(root, rel)
    parts = rel.split(os.sep)
    name = parts[-1]
    if name.endswith(".pcd.bin"):
        col.add("/".join(parts[:-1]), name, {"points": np.fromfile(path, np.float32).reshape(-1, 5)})
    elif name.endswith("_lidarseg.bin"):
        col.add("lidarseg", name, {"labels": np.fromfile(path, np.uint8)})
    elif name.endswith((".jpg", ".png")):
        with open(path, "rb") as f:
            col.add("/".join(parts[:-1]), name, {"pixels": _decode_image(f.read())})
    elif name.endswith(".json"):
        with open(path) as f:
            obj = json.load(f)
        stream = f"table/{name[:-5]}" if len(parts) == 2 else "/".join(parts[:-1]) + f"/{name}"
        _json_records(stream, obj, col)
    else:
        with open(path, "rb") as f:
            col.add("/".join(parts[:-1]) or ".", name, {"bytes": f.read()})


def _matrix(compressed: bytes, cls):
    m = cls()
    m.ParseFromString(zlib.decompress(compressed))
    values = m.data if hasattr(m, "data") else None
    dtype = np.int32 if "Int32" in cls.__name__ else np.float32
    return np.asarray(values, dtype).reshape(tuple(m.shape.dims))


def _waymo_file(path: str, stream: str, col: Collector) -> None:
    from waymo_open_dataset import dataset_pb2

    from ogmbench.data.formats.tfrecord import iter_records

    for k, data in enumerate(iter_records(path)):
        fr = dataset_pb2.Frame()
        fr.ParseFromString(data)
        arrays = {"timestamp": np.asarray([fr.timestamp_micros], np.int64),
                  "pose": np.asarray(fr.pose.transform, np.float64)}
        for laser in fr.lasers:
            lname = dataset_pb2.LaserName.Name.Name(laser.name)
            for ri_name in ("ri_return1", "ri_return2"):
                ri = getattr(laser, ri_name)
                key = f"laser/{lname}/{ri_name[3:]}"
                if ri.range_image_compressed:
                    arrays[f"{key}/range"] = _matrix(ri.range_image_compressed, dataset_pb2.MatrixFloat)
                if ri.camera_projection_compressed:
                    arrays[f"{key}/camera_projection"] = _matrix(ri.camera_projection_compressed,
                                                                 dataset_pb2.MatrixInt32)
                if ri.range_image_pose_compressed:
                    arrays[f"{key}/pose"] = _matrix(ri.range_image_pose_compressed, dataset_pb2.MatrixFloat)
        for im in fr.images:
            cname = dataset_pb2.CameraName.Name.Name(im.name)
            arrays[f"camera/{cname}/pixels"] = _decode_image(im.image)
            arrays[f"camera/{cname}/pose"] = np.asarray(im.pose.transform, np.float64)
        arrays["labels"] = np.asarray(
            [[b.box.center_x, b.box.center_y, b.box.center_z, b.box.length, b.box.width, b.box.height,
              b.box.heading, b.metadata.speed_x, b.metadata.speed_y, b.type] for b in fr.laser_labels],
            np.float64).reshape(-1, 10)
        arrays["label_ids"] = "\n".join(f"{b.id}:{b.num_lidar_points_in_box}" for b in fr.laser_labels)
        if fr.map_features:
            arrays["map_features"] = b"".join(m.SerializeToString() for m in fr.map_features)
        rest = dataset_pb2.Frame()
        rest.CopyFrom(fr)
        for field in ("lasers", "images", "laser_labels", "map_features", "pose"):
            rest.ClearField(field)
        arrays["rest"] = rest.SerializeToString(deterministic=True)
        col.add(stream, str(k), arrays)


def dataset_content(root: str) -> Content:
    """Decoded content of a simulated nuScenes dataroot or folder of Waymo segments (see module
    docstring): ``{stream: {"_frames": [frame names], array: [FrameDigest per frame]}}``."""
    col = Collector()
    files = sorted(os.path.relpath(os.path.join(d, f), root)
                   for d, _, fs in os.walk(root) for f in fs)
    for rel in files:
        if rel.endswith(".tfrecord"):
            _waymo_file(os.path.join(root, rel), f"segment/{rel}", col)
        else:
            _nuscenes_file(root, rel, col)
    return col.result()


def traffic_content(traj) -> Content:
    """Per-time-step content of a ``Trajectories`` (the traffic model's output)."""
    col = Collector()
    for k in range(traj.pose.shape[0]):
        col.add("traffic", str(k), {"pose": traj.pose[k], "speed": traj.speed[k],
                                    "present": traj.present[k], "blocker": traj.extra["blocker"][k]})
    return col.result()


def content_to_json(content: Content) -> dict:
    return {s: {k: (v if k == "_frames" else [None if d is None else d.to_json() for d in v])
                for k, v in arrs.items()} for s, arrs in content.items()}


def content_from_json(obj: dict) -> Content:
    return {s: {k: (v if k == "_frames" else [None if d is None else FrameDigest.from_json(d) for d in v])
                for k, v in arrs.items()} for s, arrs in obj.items()}


def compare_content(want: Content, have: Content) -> list[str]:
    """One line per differing (stream, array): the first differing frame and how it differs;
    streams or arrays present on one side only. Empty when the content is identical."""
    out = []
    for stream in sorted(set(want) | set(have)):
        if stream not in have or stream not in want:
            out.append(f"{stream}: only in the {'reference' if stream in want else 'output'}")
            continue
        w, h = want[stream], have[stream]
        if w["_frames"] != h["_frames"]:
            out.append(f"{stream}: frames differ ({len(w['_frames'])} in the reference, "
                       f"{len(h['_frames'])} in the output)")
            continue
        for arr in sorted((set(w) | set(h)) - {"_frames"}):
            if arr not in w or arr not in h:
                out.append(f"{stream}: array {arr} only in the {'reference' if arr in w else 'output'}")
                continue
            diff = [i for i, (a, b) in enumerate(zip(w[arr], h[arr])) if a != b]
            if not diff:
                continue
            i = diff[0]
            a, b = w[arr][i], h[arr][i]
            how = (f"shape {a.shape} vs {b.shape}, mean {a.mean!r} vs {b.mean!r}"
                   if a is not None and b is not None else "missing on one side")
            out.append(f"{stream}: array {arr} differs in {len(diff)} of {len(w[arr])} frames, first "
                       f"at frame {i} ({w['_frames'][i]}): {how} (tolerance {TOLERANCE:g})")
    return out
