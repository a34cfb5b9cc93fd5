# femseg container: the same steps as `make` on a developer machine (scripts/bootstrap.sh).
#   docker build -t femseg -f docker/Dockerfile .
#   docker run --rm femseg                       # make test (serial + 2 MPI ranks)
#   docker run --rm -v "$PWD/runs:/femseg/runs" femseg make demo
FROM python:3.12-slim-bookworm

# gmsh's PyPI wheel links X11/OpenGL client libraries even when run headless.
RUN apt-get update && apt-get install -y --no-install-recommends \
        make git libglu1-mesa libgl1 libxrender1 libxcursor1 libxft2 libxinerama1 libfontconfig1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /femseg
COPY . /femseg
RUN bash scripts/bootstrap.sh
ENV OMP_NUM_THREADS=1 MPLBACKEND=Agg
CMD ["make", "test"]
