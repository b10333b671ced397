"""Loads a pve model.safetensors and log.parquet with the public Python packages."""
import json
import sys
from pathlib import Path

import polars as pl
from safetensors import safe_open
from safetensors.numpy import load_file

out = Path(sys.argv[1])
tensors = load_file(out / "model.safetensors")
with safe_open(out / "model.safetensors", framework="numpy") as f:
    meta = f.metadata()
log = pl.read_parquet(out / "log.parquet")
print(json.dumps({
    "shapes": {k: list(v.shape) for k, v in tensors.items()},
    "dtype": str(tensors["fc3.bias"].dtype),
    "metadata": meta,
    "log_rows": log.height,
    "log_columns": log.columns,
}))
