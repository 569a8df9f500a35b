# One image for all three processes (learner, actor, clusterer); compose picks the command.
# With a registry, from the repository root: docker build -f deploy/Dockerfile -t selective-sampling .
# (--build-arg BUILD_IMAGE=… / BASE_IMAGE=… pick other bases, e.g. a mirror's). Without one,
# deploy/build-images.sh assembles the same image from this machine's binaries and libraries.
ARG BUILD_IMAGE=rust:1.95-bookworm
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BUILD_IMAGE} AS build
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libhdf5-dev python3 python3-pip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
# MuJoCo from the pinned PyPI wheel and the gymnasium XMLs, exactly as on a workstation.
RUN scripts/setup-deps.sh && cargo build --release --locked -p learner -p actor -p clusterer

FROM ${BASE_IMAGE}
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libhdf5-103-1 ca-certificates \
 && rm -rf /var/lib/apt/lists/*
# The binaries carry an rpath to the folder MuJoCo was built against, so it keeps its path.
COPY --from=build /src/.deps/mujoco/lib/ /src/.deps/mujoco/lib/
COPY --from=build /src/target/release/learner /src/target/release/actor /src/target/release/clusterer /usr/local/bin/
COPY datasets/ /opt/ss/datasets/
COPY deploy/zenoh/ /opt/ss/zenoh/
WORKDIR /data
# Every process checkpoints or is stateless, so SIGTERM (docker stop) is a clean stop.
STOPSIGNAL SIGTERM
CMD ["learner", "--help"]
