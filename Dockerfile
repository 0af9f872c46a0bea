# drhcc in a container: `drhcc sim ...` (the simulator and router) or `drhcc agent ...`
# (an agent host). README.md, "Containers", has the compose file that runs a swarm.
#
#   docker build -t drhcc .                          # from PyPI, on python:3.11-slim
#   pip wheel . -w WHEELS                            # offline: wheels made on the host
#   docker build -t drhcc -f Dockerfile WHEELS       #   are the whole build context
#   docker build --build-arg BASE=IMAGE ...          # another base with python3 -m venv
#
# The build context decides the route: a folder of wheels (drhcc-*.whl among them)
# installs from those wheels alone (pip --no-index, no network needed), the source tree
# installs drhcc and its dependencies from PyPI. Either way the project goes into a venv
# (/opt/drhcc), which Debian's own Python requires (PEP 668). The wheels must match the
# image's Python and platform (python:3.11-slim and Debian bookworm: CPython 3.11).
ARG BASE=python:3.11-slim
FROM ${BASE}
# One stage: the context stays in this COPY layer (a wheelhouse: about 100 MB), since the
# legacy builder has no RUN --mount; a second stage copying only the venv built 15 s slower.
COPY . /src
RUN python3 -m venv /opt/drhcc \
 && if ls /src/drhcc-*.whl >/dev/null 2>&1; then \
      /opt/drhcc/bin/pip install --no-cache-dir --no-index --find-links /src drhcc; \
    else \
      /opt/drhcc/bin/pip install --no-cache-dir /src; \
    fi \
 && rm -rf /src
ENV PATH=/opt/drhcc/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib
WORKDIR /work
ENTRYPOINT ["drhcc"]
CMD ["--help"]
