# pfem-dolfinx on Debian 13 (trixie): dolfinx, PETSc, MPI and gmsh from Debian.
# Build from the project root:  docker build -f docker/Dockerfile -t pfem-dolfinx .
# The newest Debian dolfinx (0.11 in December 2026):  --build-arg DEBIAN=sid
# The package list is docker/debian-packages.txt, shared with scripts/setup.sh
# and .ci/debian-root.sh (the chroot stand-in used where there is no Docker, with
# the same two suites: .ci/debian13.sh and .ci/debian-sid.sh).
ARG DEBIAN=trixie
FROM debian:${DEBIAN}

ENV DEBIAN_FRONTEND=noninteractive \
    OMP_NUM_THREADS=1 \
    OMPI_ALLOW_RUN_AS_ROOT=1 \
    OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 \
    OMPI_MCA_btl=self,sm

# Copy only the list first so this layer is cached until the list changes.
COPY docker/debian-packages.txt /tmp/debian-packages.txt
RUN apt-get update \
 && sed 's/#.*//' /tmp/debian-packages.txt | xargs apt-get install -y --no-install-recommends \
 && rm -rf /var/lib/apt/lists/* /tmp/debian-packages.txt

COPY . /src
WORKDIR /src
RUN make -C /src setup
