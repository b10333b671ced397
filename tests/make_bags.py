"""Writes pve's own rendered episodes as logs from stock tools, so that importing them can be
checked against the known true state:

  ros2      a ROS 2 bag in MCAP (rosbag2's layout: ros2msg schemas, cdr messages) written with
            mcap-ros2-support: sensor_msgs/msg/CompressedImage (JPEG) or sensor_msgs/msg/Image
            (--raw ENCODING), sensor_msgs/msg/JointState (position = theta, velocity =
            theta_dot, effort = the action), geometry_msgs/msg/Twist (linear.x = the action)
  foxglove  a Foxglove recording written with the protobuf writer: foxglove.CompressedImage
            (JPEG), plus JSON channels /cmd {"effort": [a]} and /joint_states
  foxglove-json   the same with foxglove.CompressedImage in JSON (base64 data)

usage: make_bags.py DATASET OUT.mcap FORMAT [--raw ENCODING | --png] [--quality Q] [--subsampling 444|422|420]
                    [--chunk-size B] [--gap-after STEP --gap-seconds S] [--camera-latency S] [--backwards]
"""
import argparse
import base64
import io
import json
from pathlib import Path

import polars as pl
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
DEFS = {
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n" + HEADER,
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + HEADER,
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\n"
    "float64[] velocity\nfloat64[] effort\n" + HEADER,
    "geometry_msgs/msg/Twist": "Vector3 linear\nVector3 angular\n"
    "================================================================================\n"
    "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n",
}


def episodes(dataset: Path):
    """(log_time, rgb bytes, size, qpos, qvel, action) per step, in log-time order."""
    manifest = pl.read_parquet(dataset / "manifest.parquet")
    steps = {}
    for name in manifest["file"].unique(maintain_order=True):
        with open(dataset / name, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message, m in reader.iter_decoded_messages():
                s = steps.setdefault(message.log_time, {})
                if schema.name == "foxglove.RawImage":
                    s["rgb"], s["size"] = m.data, m.width
                elif schema.name == "pve.State":
                    s["qpos"], s["qvel"] = list(m.qpos), list(m.qvel)
                elif schema.name == "pve.Action":
                    s["action"] = list(m.values)
    return [(t, s["rgb"], s["size"], s["qpos"], s["qvel"], s["action"]) for t, s in sorted(steps.items())]


SUBSAMPLING = {"444": 0, "422": 1, "420": 2}
OPTIONS = {"quality": 95, "subsampling": "444"}


def jpeg(rgb, size, quality):
    buf = io.BytesIO()
    # 4:4:4 by default (no chroma subsampling): the tests compare decoded and rendered frames.
    Image.frombytes("RGB", (size, size), rgb).save(
        buf, format="JPEG", quality=quality, subsampling=SUBSAMPLING[OPTIONS["subsampling"]])
    return buf.getvalue()


def png(rgb, size):
    buf = io.BytesIO()
    Image.frombytes("RGB", (size, size), rgb).save(buf, format="PNG")
    return buf.getvalue()


def write_ros2(steps, out, raw, quality, backwards, chunk_size, as_png, latency):
    from mcap_ros2.writer import Writer

    with open(out, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        schemas = {name: w.register_msgdef(name, text) for name, text in DEFS.items()}
        for i, (t, rgb, size, qpos, qvel, action) in enumerate(steps):
            if backwards and i == len(steps) // 2:
                t -= 100_000_000
            header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "camera"}
            if raw:
                px = Image.frombytes("RGB", (size, size), rgb)
                data = {"rgb8": px, "bgr8": Image.merge("RGB", px.split()[::-1]), "mono8": px.convert("L")}.get(raw, px)
                data = data.tobytes()
                channels = 1 if raw == "mono8" else 3
                msg = {"header": header, "height": size, "width": size, "encoding": raw, "is_bigendian": 0,
                       "step": size * channels, "data": data}
                w.write_message("/camera/image_raw", schemas["sensor_msgs/msg/Image"], msg, t + latency, t + latency)
            else:
                data = png(rgb, size) if as_png else jpeg(rgb, size, quality)
                msg = {"header": header, "format": "png" if as_png else "jpeg", "data": data}
                topic, schema = "/camera/image_raw/compressed", schemas["sensor_msgs/msg/CompressedImage"]
                w.write_message(topic, schema, msg, t + latency, t + latency)
            joints = {"header": header, "name": ["hinge"], "position": qpos[:1], "velocity": qvel[:1], "effort": action}
            w.write_message("/joint_states", schemas["sensor_msgs/msg/JointState"], joints, t, t)
            twist = {"linear": {"x": action[0], "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}
            w.write_message("/cmd_vel", schemas["geometry_msgs/msg/Twist"], twist, t, t)
        w.finish()


def write_foxglove(steps, out, quality, as_json):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer
    from mcap_protobuf.schema import build_file_descriptor_set

    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="pve tests")
        if as_json:
            schema = {"type": "object", "properties": {"timestamp": {"type": "object"}, "frame_id": {"type": "string"},
                                                       "data": {"type": "string", "contentEncoding": "base64"},
                                                       "format": {"type": "string"}}}
            image_schema = w.register_schema("foxglove.CompressedImage", "jsonschema", json.dumps(schema).encode())
            image_ch = w.register_channel("/camera", "json", image_schema)
        else:
            fds = build_file_descriptor_set(CompressedImage).SerializeToString()
            image_schema = w.register_schema("foxglove.CompressedImage", "protobuf", fds)
            image_ch = w.register_channel("/camera", "protobuf", image_schema)
        any_schema = w.register_schema("", "", b"")
        cmd_ch = w.register_channel("/cmd", "json", any_schema)
        joints_ch = w.register_channel("/joint_states", "json", any_schema)
        for t, rgb, size, qpos, qvel, action in steps:
            data = jpeg(rgb, size, quality)
            if as_json:
                msg = json.dumps({"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "camera",
                                  "format": "jpeg", "data": base64.b64encode(data).decode()}).encode()
            else:
                m = CompressedImage(frame_id="camera", format="jpeg", data=data)
                m.timestamp.FromNanoseconds(t)
                msg = m.SerializeToString()
            w.add_message(image_ch, log_time=t, data=msg, publish_time=t)
            w.add_message(cmd_ch, log_time=t, data=json.dumps({"effort": action}).encode(), publish_time=t)
            joints = {"position": qpos[:1], "velocity": qvel[:1]}
            w.add_message(joints_ch, log_time=t, data=json.dumps(joints).encode(), publish_time=t)
        w.finish()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("format", choices=["ros2", "foxglove", "foxglove-json"])
    ap.add_argument("--raw", help="sensor_msgs/msg/Image with this encoding instead of JPEG")
    ap.add_argument("--quality", type=int, default=95)
    ap.add_argument("--subsampling", choices=sorted(SUBSAMPLING), default="444", help="JPEG chroma subsampling")
    ap.add_argument("--chunk-size", type=int, default=1024 * 1024, help="MCAP chunk size, bytes (ros2)")
    ap.add_argument("--png", action="store_true", help="CompressedImage frames as PNG instead of JPEG (ros2)")
    ap.add_argument("--gap-after", type=int, help="shift every step from this one on by --gap-seconds")
    ap.add_argument("--gap-seconds", type=float, default=2.0)
    ap.add_argument("--camera-latency", type=float, default=0.0,
                    help="s by which images are logged after their header stamp (ros2)")
    ap.add_argument("--backwards", action="store_true", help="one step 0.1 s back in log time")
    a = ap.parse_args()
    OPTIONS["subsampling"] = a.subsampling
    steps = episodes(a.dataset)
    if a.gap_after is not None:
        shift = int(a.gap_seconds * 1e9)
        steps = [(t + shift if i >= a.gap_after else t, *rest) for i, (t, *rest) in enumerate(steps)]
    if a.format == "ros2":
        write_ros2(steps, a.out, a.raw, a.quality, a.backwards, a.chunk_size, a.png, int(a.camera_latency * 1e9))
    else:
        write_foxglove(steps, a.out, a.quality, a.format == "foxglove-json")
    print(json.dumps({"steps": len(steps)}))


if __name__ == "__main__":
    main()
