"""Reads a pve dataset with the public Python MCAP readers, no generated code: the schemas
embedded in the files are all it needs. Prints a JSON summary for the Rust test to compare."""
import hashlib
import json
import sys
from pathlib import Path

import polars as pl
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

root = Path(sys.argv[1])
manifest = pl.read_parquet(root / "manifest.parquet")
first_file = root / manifest["file"][0]
out = {"manifest_rows": manifest.height, "manifest_columns": manifest.columns}
with open(first_file, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    out["metadata"] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    counts = {}
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        key = (channel.topic, decoded.pve_episode if schema.name == "foxglove.RawImage" else decoded.episode)
        if schema.name == "foxglove.RawImage" and "image" not in out:
            out["image"] = {
                "schema": schema.name,
                "episode": decoded.pve_episode,
                "step": decoded.pve_step,
                "width": decoded.width,
                "height": decoded.height,
                "encoding": decoded.encoding,
                "sha256": hashlib.sha256(decoded.data).hexdigest(),
                "log_time": message.log_time,
            }
        if schema.name == "pve.State" and "state" not in out:
            out["state"] = {
                "episode": decoded.episode,
                "step": decoded.step,
                "qpos": list(decoded.qpos),
                "qvel": list(decoded.qvel),
                "targets": list(decoded.targets),
                "targets_names": channel.metadata.get("targets"),
            }
    out["counts"] = counts
print(json.dumps(out))
