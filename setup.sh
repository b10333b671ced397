#!/usr/bin/env bash
# pve set-up and entry point. Idempotent: a second run only checks and takes seconds.
#   ./setup.sh run    set up, build, and run the small default pipeline (pipelines/quick.toml)
#   ./setup.sh test   set up (plus the Python readers used by the interop tests), build, run all tests
#   ./setup.sh deps   set up only
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)

MUJOCO_VERSION=3.17.0
# The PyPI wheel we take libmujoco from, pinned by file and by hash of the library inside it.
MUJOCO_WHEEL=mujoco-3.17.0-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl
MUJOCO_WHEEL_SHA256=d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874
MUJOCO_SO_SHA256=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
MJ_DIR="$ROOT/third_party/mujoco-$MUJOCO_VERSION/lib"
# EGL for headless rendering; DejaVu Sans for the text in PNG figures; libjpeg-turbo (found
# through pkg-config) for the JPEG frames of imported logs.
APT_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri fonts-dejavu-core libturbojpeg0-dev pkg-config"
PY_TEST_PACKAGES="mcap==1.6.0 mcap-protobuf-support==0.6.0 mcap-ros2-support==0.6.0 foxglove-schemas-protobuf==0.4.0 pillow==13.0.0 polars==2.2.0 numpy==2.4.6 safetensors==0.8.0 rerun-sdk==0.36.3"

say() { echo "[setup] $*" >&2; }

need_apt() {
  local missing=()
  # Debian's python3 has no venv/pip module until python3-venv is installed.
  python3 -c "import ensurepip, venv" 2>/dev/null || missing+=(python3-venv)
  for p in $APT_PACKAGES; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    say "installing Debian packages (headless EGL rendering, figure font): ${missing[*]}"
    local sudo=""
    if [ "$(id -u)" -ne 0 ]; then
      command -v sudo >/dev/null || { say "need root or sudo to install: ${missing[*]}"; exit 1; }
      sudo=sudo
    fi
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
}

need_mujoco() {
  local so="$MJ_DIR/libmujoco.so.$MUJOCO_VERSION"
  if [ -f "$so" ] && echo "$MUJOCO_SO_SHA256  $so" | sha256sum -c --status; then
    [ -L "$MJ_DIR/libmujoco.so" ] || ln -sf "libmujoco.so.$MUJOCO_VERSION" "$MJ_DIR/libmujoco.so"
    return
  fi
  say "fetching MuJoCo $MUJOCO_VERSION from the PyPI wheel"
  need_venv
  local tmp; tmp=$(mktemp -d)
  "$ROOT/.venv/bin/python" -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: --python-version 3.11 \
    --implementation cp --platform manylinux_2_28_x86_64 -d "$tmp" "mujoco==$MUJOCO_VERSION"
  echo "$MUJOCO_WHEEL_SHA256  $tmp/$MUJOCO_WHEEL" | sha256sum -c --status \
    || { say "sha256 mismatch for $MUJOCO_WHEEL"; exit 1; }
  python3 - "$tmp/$MUJOCO_WHEEL" "$tmp/x" <<'PY'
import sys, zipfile
z = zipfile.ZipFile(sys.argv[1])
z.extractall(sys.argv[2], [n for n in z.namelist() if n.startswith("mujoco/libmujoco.so")])
PY
  echo "$MUJOCO_SO_SHA256  $tmp/x/mujoco/libmujoco.so.$MUJOCO_VERSION" | sha256sum -c --status \
    || { say "sha256 mismatch for libmujoco.so.$MUJOCO_VERSION"; exit 1; }
  mkdir -p "$MJ_DIR"
  mv "$tmp/x/mujoco/libmujoco.so.$MUJOCO_VERSION" "$so.tmp" && mv "$so.tmp" "$so"
  ln -sf "libmujoco.so.$MUJOCO_VERSION" "$MJ_DIR/libmujoco.so"
  rm -rf "$tmp"
}

need_venv() {
  # A project-local virtualenv: pip for the MuJoCo download, the Python readers for tests.
  [ -x "$ROOT/.venv/bin/python" ] || python3 -m venv "$ROOT/.venv"
}

need_python_readers() {
  # Into the project-local virtualenv, so the interop tests never touch the system Python.
  need_venv
  local venv="$ROOT/.venv"
  local stamp="$venv/.pve-packages"
  if [ "$(cat "$stamp" 2>/dev/null)" != "$PY_TEST_PACKAGES" ]; then
    say "installing Python readers into .venv: $PY_TEST_PACKAGES"
    "$venv/bin/python" -m pip install -q --disable-pip-version-check $PY_TEST_PACKAGES
    echo "$PY_TEST_PACKAGES" > "$stamp"
  fi
}

# The Slurm executor's test starts a private single-node cluster (tests/slurm/start.sh).
need_slurm() {
  APT_PACKAGES="slurm-wlm munge" need_apt
}
deps() {
  need_apt
  need_mujoco
}

cmd=${1:-run}
case "$cmd" in
  deps) deps ;;
  run)
    deps
    cargo build --release --locked -q
    ./target/release/pve run pipelines/quick.toml
    ;;
  test)
    deps
    need_slurm
    need_python_readers
    PVE_PYTHON="$ROOT/.venv/bin/python" cargo test --release --locked
    ;;
  *) echo "usage: $0 [run|test|deps]" >&2; exit 2 ;;
esac
