#!/usr/bin/env bash
# Builds the compose cluster's two images on a machine with no container registry:
#   selective-sampling:latest             learner, actor, clusterer and the libraries they load
#   selective-sampling-prometheus:latest  Debian's prometheus package and the libraries it loads
# Each is a root filesystem assembled from files this machine already has (the project's release
# binaries, Debian's packages) and `docker import`ed, so nothing is pulled. With a registry,
# `docker build -f deploy/Dockerfile .` makes the same project image from debian:bookworm-slim.
# Usage: deploy/build-images.sh [--bin-dir DIR]
#   --bin-dir: take learner, actor and clusterer from DIR instead of building them (the suite's
#   compose test passes the binaries it was built with).
# Needs docker; installs Debian's prometheus if it is missing.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bins=
case ${1:-} in
  --bin-dir) bins=$(cd "${2:?--bin-dir needs a folder}" && pwd) ;;
  "") ;;
  *) echo "build-images: unknown argument '$1' (known: --bin-dir DIR)" >&2; exit 2 ;;
esac

scripts/setup-deps.sh
if [ -z "$bins" ]; then
  scripts/build.sh   # the suite's build, so the images hold the binaries the tests ran
  bins=$root/target/release
fi
for b in learner actor clusterer; do
  [ -x "$bins/$b" ] || { echo "build-images: $bins/$b is missing" >&2; exit 1; }
done
if ! command -v prometheus > /dev/null; then
  echo "build-images: installing Debian's prometheus package" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends prometheus > /dev/null
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# Copies each file, and every shared library ldd says it loads, into rootfs $1 at the same path:
# the binaries carry an rpath to MuJoCo's folder, so keeping paths keeps them loadable.
add() {
  local fs=$1; shift
  local f lib
  for f in "$@"; do
    mkdir -p "$fs$(dirname "$f")"
    cp -L "$f" "$fs$f"
    while read -r lib; do
      [ -e "$fs$lib" ] && continue
      mkdir -p "$fs$(dirname "$lib")"
      cp -L "$lib" "$fs$lib"
    done < <(ldd "$f" 2> /dev/null | grep -o '/[^ ]*' | sort -u)
  done
}

base() { # a root filesystem with a shell (the learner's resume-or-start command needs one)
  local fs=$1
  add "$fs" /bin/sh /bin/dash
  mkdir -p "$fs/tmp" "$fs/data" "$fs/etc"
  chmod 1777 "$fs/tmp"
  printf 'root:x:0:0:root:/root:/bin/sh\nnobody:x:65534:65534:nobody:/nonexistent:/bin/sh\n' > "$fs/etc/passwd"
  printf 'root:x:0:\nnogroup:x:65534:\n' > "$fs/etc/group"
  printf 'hosts: files dns\n' > "$fs/etc/nsswitch.conf"
}

fs=$work/ss
base "$fs"
mkdir -p "$fs/usr/local/bin" "$fs/opt/ss"
for b in learner actor clusterer; do
  add "$fs" "$bins/$b"
  # The release profile keeps debug info for profiling; the image does not need it (150 → ~20 MB).
  strip --strip-debug -o "$fs/usr/local/bin/$b" "$fs$bins/$b"
  rm "$fs$bins/$b"
done
cp -r datasets "$fs/opt/ss/datasets"
cp -r deploy/zenoh "$fs/opt/ss/zenoh"
# Every process checkpoints or is stateless, so docker stop's SIGTERM (the default stop signal;
# `docker import` cannot set another) is a clean stop.
tar -C "$fs" -c . | docker import \
  --change 'ENV PATH=/usr/local/bin:/usr/bin:/bin' \
  --change 'WORKDIR /data' \
  --change 'CMD ["learner", "--help"]' \
  - selective-sampling:latest > /dev/null

fs=$work/prom
base "$fs"
add "$fs" "$(command -v prometheus)"
mkdir -p "$fs/prometheus" "$fs/etc/prometheus"
if [ -d /usr/share/prometheus ]; then mkdir -p "$fs/usr/share" && cp -r /usr/share/prometheus "$fs/usr/share/"; fi
tar -C "$fs" -c . | docker import \
  --change 'WORKDIR /prometheus' \
  --change 'ENTRYPOINT ["/usr/bin/prometheus"]' \
  --change 'CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]' \
  - selective-sampling-prometheus:latest > /dev/null

docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^selective-sampling'
