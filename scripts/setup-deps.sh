#!/usr/bin/env bash
# Installs the native pieces the Rust build needs into .deps/ (git-ignored), checked against pinned sums:
#   .deps/mujoco/lib/libmujoco.so.3.17.0 (+ libmujoco.so link)  from the PyPI wheel mujoco==3.17.0
#   .deps/mujoco/include/                                        headers from the same wheel
#   .deps/gymnasium/assets/*.xml                                 model files from the wheel gymnasium==1.4.0
#   libhdf5-dev (Debian package) when its headers are missing
# With --oracle it also builds .deps/venv, the Python oracle the parity tests compare against.
# Idempotent: a finished install is recognised by its stamp and costs nothing.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
deps="$root/.deps"
python=${PYTHON:-python3}

# Wheels are pinned by file name and SHA-256, so a changed upload on the index fails loudly here.
MUJOCO_WHEEL=mujoco-3.17.0-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl
MUJOCO_WHEEL_SHA=d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874
MUJOCO_LIB_SHA=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
GYM_WHEEL=gymnasium-1.4.0-py3-none-any.whl
GYM_WHEEL_SHA=1cb947c59e7c72d8eabb2c2274c00cd20948e69f8452a9ef4092223be24fdf0e
declare -A XML_SHA=(
  [ant.xml]=cd5f83ef0ea35b0969e65d360c5bacd5b74ccaef6b27e4433b5168c605e3e2be
  [half_cheetah.xml]=11797a5d69e8ac955e89ca6fdd3a0087f1c990094fda401ac51420de1b6c5494
  [hopper.xml]=3ce93a055ffdcd83c0c701d2400768e40d2cbb9532f3c4ae33377c27f8b39f9e
  [walker2d.xml]=ac13373c7ac9003a5311c4704b314ed11149b3dd7600bbc02770487300f9ad2d
  [reacher.xml]=3fabc64fc738326485a8231a9a649f784090a0c3d8215f8d2ccd6038b8e60cc4
)

die() { echo "setup-deps: $*" >&2; exit 1; }
check_sha() { # file expected
  local got
  got=$(sha256sum "$1" | cut -d' ' -f1)
  [ "$got" = "$2" ] || die "$1: SHA-256 $got, expected $2 (delete .deps/ and rerun scripts/setup-deps.sh)"
}

native_ok() {
  [ -f "$deps/.native-ok" ] || return 1
  check_sha "$deps/mujoco/lib/libmujoco.so.3.17.0" "$MUJOCO_LIB_SHA"
  for f in "${!XML_SHA[@]}"; do check_sha "$deps/gymnasium/assets/$f" "${XML_SHA[$f]}"; done
}

install_native() {
  local dl="$deps/download"
  mkdir -p "$dl"
  if [ ! -f "$dl/$MUJOCO_WHEEL" ]; then
    echo "setup-deps: downloading mujoco==3.17.0 wheel"
    "$python" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
      --implementation cp --abi cp311 --platform manylinux_2_28_x86_64 -d "$dl" mujoco==3.17.0 \
      || die "pip could not download mujoco==3.17.0"
  fi
  if [ ! -f "$dl/$GYM_WHEEL" ]; then
    echo "setup-deps: downloading gymnasium==1.4.0 wheel"
    "$python" -m pip download --quiet --no-deps -d "$dl" gymnasium==1.4.0 \
      || die "pip could not download gymnasium==1.4.0"
  fi
  check_sha "$dl/$MUJOCO_WHEEL" "$MUJOCO_WHEEL_SHA"
  check_sha "$dl/$GYM_WHEEL" "$GYM_WHEEL_SHA"

  rm -rf "$deps/mujoco" "$deps/gymnasium"
  mkdir -p "$deps/mujoco/lib" "$deps/gymnasium/assets"
  "$python" - "$dl/$MUJOCO_WHEEL" "$dl/$GYM_WHEEL" "$deps" <<'EOF'
import sys, zipfile, os, shutil
mj, gym, deps = sys.argv[1:4]
with zipfile.ZipFile(mj) as z:
    for name in z.namelist():
        if name == "mujoco/libmujoco.so.3.17.0":
            with z.open(name) as src, open(os.path.join(deps, "mujoco/lib/libmujoco.so.3.17.0"), "wb") as dst:
                shutil.copyfileobj(src, dst)
        elif name.startswith("mujoco/include/") and not name.endswith("/"):
            out = os.path.join(deps, name)
            os.makedirs(os.path.dirname(out), exist_ok=True)
            with z.open(name) as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
prefix = "gymnasium/envs/mujoco/assets/"
wanted = {"ant.xml", "half_cheetah.xml", "hopper.xml", "walker2d.xml", "reacher.xml"}
with zipfile.ZipFile(gym) as z:
    for name in z.namelist():
        if name.startswith(prefix) and name[len(prefix):] in wanted:
            with z.open(name) as src, open(os.path.join(deps, "gymnasium/assets", name[len(prefix):]), "wb") as dst:
                shutil.copyfileobj(src, dst)
EOF
  chmod 755 "$deps/mujoco/lib/libmujoco.so.3.17.0"
  ln -sf libmujoco.so.3.17.0 "$deps/mujoco/lib/libmujoco.so"
  touch "$deps/.native-ok"
  native_ok || die "installed files do not match their pinned sums"
  echo "setup-deps: MuJoCo 3.17.0 and gymnasium 1.4.0 assets installed in .deps/"
}

# The oracle is what the Rust environments are checked against: the real gymnasium on the same MuJoCo.
install_oracle() {
  local venv="$deps/venv" req="$root/tests/oracle/requirements.txt"
  local stamp="$venv/.ok-$(sha256sum "$req" | cut -c1-16)"
  [ -f "$stamp" ] && return 0
  echo "setup-deps: building the Python oracle venv in .deps/venv (gymnasium, mujoco, ...)"
  rm -rf "$venv"
  "$python" -m venv "$venv" || die "python3 -m venv failed"
  "$venv/bin/python" -m pip install --quiet --upgrade pip >/dev/null || die "pip upgrade failed in .deps/venv"
  "$venv/bin/python" -m pip install --quiet -r "$req" || die "pip install -r tests/oracle/requirements.txt failed"
  touch "$stamp"
}

# HDF5 (expert datasets in Minari/D4RL files) is a system library: Debian's libhdf5-dev.
install_hdf5() {
  [ -f /usr/include/hdf5/serial/hdf5.h ] || [ -f /usr/include/hdf5.h ] && return 0
  command -v apt-get >/dev/null || die "libhdf5 headers are missing and apt-get is not available: install HDF5 1.10+ development files"
  [ "$(id -u)" = 0 ] || die "libhdf5 headers are missing: run 'sudo apt-get install libhdf5-dev'"
  echo "setup-deps: installing libhdf5-dev"
  DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libhdf5-dev >/dev/null \
    || die "apt-get install libhdf5-dev failed"
}

# The system tests check /metrics with promtool and run Prometheus in the compose cluster
# (Debian's prometheus package), run that cluster (docker.io's engine and docker-compose) and
# build TLS certificates with openssl; they cut networks with iproute2 (`ip netns`).
install_test_tools() {
  local missing=()
  command -v promtool >/dev/null || missing+=(prometheus)
  command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1 || missing+=(docker-compose)
  command -v dockerd >/dev/null || missing+=(docker.io)
  command -v openssl >/dev/null || missing+=(openssl)
  command -v ip >/dev/null || missing+=(iproute2)
  [ ${#missing[@]} = 0 ] && return 0
  command -v apt-get >/dev/null || die "the system tests need ${missing[*]} and apt-get is not available to install them"
  [ "$(id -u)" = 0 ] || die "the system tests need ${missing[*]}: run 'sudo apt-get install ${missing[*]}'"
  echo "setup-deps: installing ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
    || die "apt-get install ${missing[*]} failed"
}

install_hdf5
native_ok 2>/dev/null || install_native
if [ "${1:-}" = "--oracle" ]; then install_oracle; install_test_tools; fi
