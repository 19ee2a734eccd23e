# momarl runtime image.
#
#   docker build -t momarl:latest .     # dependencies from PyPI
#   docker/build-image.sh               # same, from a host-built wheelhouse (offline build)
#
# If the build context has a wheels/ directory with *.whl files, every Python
# package (dependencies and the build backend) is installed from it with
# --no-index, so the build needs no network. Otherwise pip uses PyPI as usual.
# Works with BuildKit and with the legacy builder (no RUN --mount).
ARG PYTHON_IMAGE=python:3.11-slim

# ------------------------------------------------- deps: venv with dependencies
FROM ${PYTHON_IMAGE} AS deps
# lets docker/build-image.sh prune old, untagged build-stage images (each holds a copy
# of the build context); not inherited by the runtime stage
LABEL org.momarl.stage=build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PIP_PYTHON=/opt/momarl/bin/python
# the app venv has no pip of its own: the base image's pip installs into it (PIP_PYTHON)
RUN python -m venv --without-pip /opt/momarl
# "wheel[s]" is a glob, so this COPY also works when there is no wheels/ dir.
# This layer (and so the big dependency layer) is re-used until pyproject.toml
# or the wheelhouse changes.
COPY pyproject.toml wheel[s] /build/ctx/
RUN set -eu; \
    if ls /build/ctx/*.whl >/dev/null 2>&1; then \
        echo "installing from the wheelhouse (offline)"; \
        export PIP_NO_INDEX=1 PIP_FIND_LINKS=/build/ctx; \
    fi; \
    python -c 'import tomllib; print("\n".join(tomllib.load(open("/build/ctx/pyproject.toml", "rb"))["project"]["dependencies"]))' \
        > /build/requirements.txt; \
    pip install -r /build/requirements.txt

# ------------------------------------------------- build: the project's wheel
FROM deps AS build
COPY . /build/src
RUN set -eu; \
    if ls /build/ctx/*.whl >/dev/null 2>&1; then export PIP_NO_INDEX=1 PIP_FIND_LINKS=/build/ctx; fi; \
    pip wheel --no-deps --wheel-dir /dist /build/src

# ------------------------------------------------- runtime
# (metadata steps first: with the legacy builder each step is a layer commit, so
#  only the last three steps re-run when just the project's code changed)
FROM ${PYTHON_IMAGE}
RUN useradd --create-home --uid 1000 --user-group --shell /bin/bash momarl
ENV PATH=/opt/momarl/bin:$PATH \
    PYTHONUNBUFFERED=1
WORKDIR /home/momarl
ENTRYPOINT ["momarl"]
COPY --from=deps /opt/momarl /opt/momarl
COPY --from=build /dist /tmp/dist
RUN PIP_PYTHON=/opt/momarl/bin/python PIP_ROOT_USER_ACTION=ignore PIP_DISABLE_PIP_VERSION_CHECK=1 \
        pip install --no-cache-dir --no-index --no-deps /tmp/dist/*.whl \
    && rm -rf /tmp/dist \
    && python -c 'import momarl.coordinator_free, numpy, zenoh'
USER momarl
