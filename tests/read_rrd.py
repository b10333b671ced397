"""Summarises a rerun recording for tests/viz.rs: per entity path the number of rows and, for
point clouds, the points in all rows and the largest row; plus the recording's `pve`
properties. Prints JSON."""

import json
import sys

from rerun.experimental import RrdReader

out = {"properties": {}}
for chunk in RrdReader(sys.argv[1]).stream():
    path = chunk.entity_path
    batch = chunk.to_record_batch()
    if "__properties" in path:
        for name in batch.schema.names:
            for key in ("experiment", "task", "camera", "model_sha256", "pve_version"):
                if name.endswith(key):
                    values = [v for v in batch.column(name).to_pylist() if v]
                    if values:
                        out["properties"][key] = values[-1][0] if isinstance(values[-1], list) else values[-1]
        continue
    entry = out.setdefault(path, {"rows": 0})
    entry["rows"] += chunk.num_rows
    for name in batch.schema.names:
        if name.endswith(":positions"):
            lens = [len(v) if v is not None else 0 for v in batch.column(name).to_pylist()]
            entry["points"] = entry.get("points", 0) + sum(lens)
            entry["last_points"] = max([entry.get("last_points", 0)] + lens)
print(json.dumps(out))
